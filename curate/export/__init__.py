"""Exports of curated object sets for other simulators (``curate export``)."""
