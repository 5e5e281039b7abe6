"""Kiln's algorithms: pure numpy / JAX functions, arrays and files in, arrays and files out.

Nothing here imports Ray, FastAPI, a database or an object store (tests/test_layering.py).
"""
