"""The recommender service: FastAPI app, storage and model registry (issue 4)."""
