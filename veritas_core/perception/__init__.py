"""Perception from camera images: object detection for policy features, trace planning and tracking verifiers."""
