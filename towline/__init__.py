"""Towline: cooperative aerial towing with consensus through the payload's motion."""
