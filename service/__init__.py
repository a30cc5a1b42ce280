"""The HTTP service (FastAPI): ``service.app.create_app``; run it with ``python -m service``."""
