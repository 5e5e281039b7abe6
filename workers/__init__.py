"""Kiln's Ray layer: the job driver, one thin remote wrapper per stage, and the artifact store."""
