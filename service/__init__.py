"""reachcast HTTP service: the FastAPI app (``service.app.create_app``), its micro-batcher and its CLI.

Nothing in this package loads a model at import time; the app's lifespan loads the checkpoint.
"""
