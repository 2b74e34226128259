"""Trained policies: loading them from a run folder, the evaluation sweep and videos."""
