"""What a run leaves: its record (rows and CSV), the figures of its summary, its plots."""
