"""Training, evaluation, cross-validation, the paper's studies, their reports and figures.

Stage above ``data`` and ``model``: it imports them, never the other way round. The commands'
pipelines are ``train_pipeline`` (``risk-plugin train``), ``cv`` (``cv``), ``studies``
(``experiment``) and ``episode_predict`` (``predict``); they share ``splits`` (every split),
``folds`` (the resumable fold engine), ``provenance``, ``reports`` and ``model_card``.
"""
