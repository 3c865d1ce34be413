"""What the stage programs do, joining the floors below: model/, drive/ and training/.

The BrainWAM stages' training task and the ego-status MLP's, the params they read and the
configs those make, a stage's run environment, stage 3's branches, and the evaluation's
planning of scenes and its run steps.
stages/ declares each program and calls in here; nothing below imports this package.
"""
