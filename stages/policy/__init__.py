"""The policy: encoders, language embedding, VIB, action heads, variants, datasets, checkpoints.

Import what you need from its module: ``variants`` is torch-free (the train stage's config
checks its names with it), ``checkpoint`` holds ``load_policy`` / ``Policy`` (torch), nothing
but ``language`` imports sentence_transformers.
"""
