"""The VLM stages' library: the depicted and composite filters, six-criteria candidate scoring, the
VLM selection and the small-object upgrade (the paper's automatic branch).

- :mod:`datagen.vlm.config`: the sections ``[depicted]``, ``[composite]``, ``[vlm_score]``,
  ``[vlm_select]``, ``[small_upgrade]`` (every paper threshold a default) and the endpoint each
  stage calls (``[vlm]`` with the stage's ``model`` / ``base_url`` overrides).
- :mod:`datagen.vlm.calls`: requests through the project's one client (cache, offline, retries).
- :mod:`datagen.vlm.filters`: stages ``depicted`` and ``composite``; :mod:`datagen.vlm.seams`: the
  composite stage's CPU seam pre-check.
- :mod:`datagen.vlm.scoring`: stage ``vlm_score`` and the ``scorer.vlm`` backend.
- :mod:`datagen.vlm.selection`: stages ``vlm_select`` and ``small_upgrade``.
"""
