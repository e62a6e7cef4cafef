"""DMIN-serve: the HTTP service (FastAPI + onnxruntime; never torch)."""

__version__ = "0.1.0"
