"""Settings and logging of the service."""
