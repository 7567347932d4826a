"""Simulated sources: task definitions, built-in scenes, experts and the collector."""
