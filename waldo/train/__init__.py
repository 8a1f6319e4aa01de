"""Training WALDO on simulator data: augmentations (``augment``), samples and the training forward
(``samples``), batches (``data``), the objective (``loss``), validation diagnostics
(``validation``), the loop (``loop``), its curves (``curves``) and its state on disk (``state``).

See ``waldo/train/README.md`` for the object split and the data recipe.
"""
