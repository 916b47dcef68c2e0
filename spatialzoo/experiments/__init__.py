"""The thesis' chapter experiments: set-ups, evaluations and their figures, as functions a script, notebook or
chapter subcommand (``spatialzoo rfid ...``, ``spatialzoo search evaluate``) calls.

They sit beside ``spatialzoo.zoo`` (the CLI adapters) rather than in ``inference``: an experiment combines a
chapter's data, models and samplers and writes tables and figures, which is neither a sampler nor a CLI
adapter. One module per chapter, named like the chapter: ``experiments/rfid.py``, ``experiments/search.py``.
"""
