"""Episode files, recording (scenarios and traffic), datasets, windows, generation."""
