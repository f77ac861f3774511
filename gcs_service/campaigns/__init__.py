"""Scripted fault campaigns: specification, the runner, scoring, the detector replay
for threshold trade-offs, and reports."""
