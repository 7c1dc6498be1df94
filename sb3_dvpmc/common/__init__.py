"""Parts shared by the model-based algorithms: models, normalisation, planners and trajectory scoring."""
