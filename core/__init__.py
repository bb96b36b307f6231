"""safelane.core: the base layer every package may import.

Errors, atomic file writes and hashing, strict JSON records, crash points for the fault suite, the
state and action definitions, the recorded episode, and the adapter that turns a command's typed
config into its command-line options and config files. It imports only the standard library,
numpy, pydantic and PyYAML, and nothing in it has a side effect at import.
"""
