"""Example controller configurations, installed as package data (``rt.resources.example_config``)."""
