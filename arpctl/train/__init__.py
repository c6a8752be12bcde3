"""Training: the one loop (Stage I, Stage II), run folders and checkpoints, schedules, the driver of `arpctl train`."""
