"""safelane.core: the base layer every package may import.

Errors, atomic file writes and hashing, strict JSON records, crash points for the fault suite, and
the state and action definitions. It imports only the standard library and numpy/pydantic, and
nothing in it has a side effect at import.
"""
