"""Zenoh router service (``python -m services.router``); see services/router/__main__.py."""
