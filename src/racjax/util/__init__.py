"""Small helpers below every layer: progress display."""
