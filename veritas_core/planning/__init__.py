"""Trace planning: the paper's plan formats, their validation and repair, a VLM client, and planners."""
