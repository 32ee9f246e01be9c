"""Builders that read like the block diagram: scenario, station, controller, trial, CLI."""
