"""Stage programs used only by the engine tests (registered via $BRAINWAM_PROGRAMS)."""
