"""The independent cell monitor process (``python -m services.monitor``)."""
