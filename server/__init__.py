"""The HTTP service on top of the slam library: ``create_app`` in server.app."""
