"""Ingest sources: turn panoramas from somewhere into the local panorama-folder format."""
