"""The HTTP service of ``dispatch``: ``create_app()`` in :mod:`api.main`."""
