"""HTTP layer of the memory service: thin routes over the plain-Python cores."""
