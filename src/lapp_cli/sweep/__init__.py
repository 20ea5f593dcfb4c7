"""Multi-run experiments: `lapp sweep` (tasks x settings x seeds, locally or on Ray) and `lapp report`."""
