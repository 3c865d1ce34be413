"""Stage programs used only by tests, registered through $BRAINWAM_PROGRAMS."""
