"""Kiln's user-facing layer: the CLI, and (as it lands) the REST API, job database and dashboard.

Never imports JAX: anything heavy runs in workers/ or pipeline/.
"""
