"""Scoring candidate boxes without a VLM (the ``geometric`` scorer) and fine-tuning data for a VLM scorer.

- :mod:`datagen.scoring.labels`: the sub-score bins (error against ground truth -> 0..2);
- :mod:`datagen.scoring.features`: what the pipeline measured about each candidate;
- :mod:`datagen.scoring.model`: the calibrated model (fit with scikit-learn, stored as JSON with its data hash);
- :mod:`datagen.scoring.score`: scoring a workspace's candidates and measuring a scorer against GT;
- :mod:`datagen.scoring.sft`: ``datagen vlm make-sft``, perturbed boxes and chat records for a VLM scorer.
"""
