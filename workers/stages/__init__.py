"""The job's stages: one thin module per built stage (`ingest`, `poses`, `field`).

A stage function is `run(store, job_id, config, progress) -> figures`: it reads the outputs of
the stages it needs from the artifact store, calls `pipeline/`, writes its outputs under
`jobs/<job_id>/<folder>/`, reports `progress(fraction in [0, 1], message)`, and returns a dict
of JSON figures (a figure named `note` is shown beside its status in the time table). It knows
nothing of Ray: the job driver (workers/job_driver.py) runs it as a Ray task, clears its folder
first, measures it, and writes its `done.json`. `base.Stage` declares a stage; each method's
graph of them is in workers/stage_graph.py.

This package imports nothing itself, so a task that unpickles one stage loads only that
stage's module (the field's JAX stays out of the ingest task).
"""
