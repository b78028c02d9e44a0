"""Readers of recorded datasets, each converting one public format into the project's dataset format."""
