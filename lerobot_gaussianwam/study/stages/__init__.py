"""The study's stages, one module per family; ``runner`` runs them in order."""
