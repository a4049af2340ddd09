"""pipeline: the staged batch jobs (scenes, trace, gt, ...) around dpm_core.

Each stage is one module with one Hydra entry point, ``python -m pipeline.<stage>``;
``python -m pipeline.run stages=[...]`` runs several in order. Stages meet only
through artifacts on disk (see README: "Run folder layout").
"""
