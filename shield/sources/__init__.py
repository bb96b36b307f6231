"""The built-in risk sources, one module each, and a user's own (:mod:`~safelane.shield.sources.user`).

Each is registered by name in :data:`safelane.shield.specs.SOURCES` with the function that builds it.
"""
