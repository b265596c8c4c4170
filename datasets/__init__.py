"""Frames, sequences, readers for recorded formats, synthetic worlds and corruptions."""
