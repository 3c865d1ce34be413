"""What the stage programs do, joining the floors below: model/, drive/ and training/.

The BrainWAM stages' training task and the ego-status MLP's, the params they read and the
configs those make, a stage's run environment, and the planning of evaluation scenes.
stages/ declares each program and calls in here; nothing below imports this package.
"""
