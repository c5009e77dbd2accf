"""What a run leaves on disk: result files and their formats, run directories (run.json, locks,
resume), summaries and provenance."""
