"""Domain services of the recommender: the model registry and the advisor."""
