"""Model backends that are declared but not written yet: ``backends list`` shows them as
``not_implemented`` and choosing one is a clear "not implemented: ..." error at setup.

Each names the model of the WildDet3D-Data pipeline it stands for. They become real adapters
(with loading code for local checkpoints) in their own modules. The candidate generators did:
``datagen.models.sam3d``, ``mood3d``, ``detany3d`` and ``labelany3d``; their names stay importable
from here for installs whose entry points still point at this module.
"""

from __future__ import annotations

from datagen.models.detany3d import DetAny3dGenerator
from datagen.models.labelany3d import LabelAny3dGenerator
from datagen.models.mood3d import Mood3dGenerator
from datagen.models.sam3d import Sam3dGenerator

__all__ = ["DetAny3dGenerator", "InvSRSuperRes", "LabelAny3dGenerator", "MoGe2Depth", "Mood3dGenerator",
           "PerspectiveFieldsGravity", "RealEsrganSuperRes", "Sam3dGenerator", "VlmScorer", "WildCameraIntrinsics"]

# The geometry and super-resolution models became real adapters; these names keep entry points written
# before that (``datagen.models.pending:MoGe2Depth``) resolving to them until the installed metadata is
# refreshed.
from datagen.models.invsr import InvSRSuperRes  # noqa: E402,F401
from datagen.models.moge2 import MoGe2Depth  # noqa: E402,F401
from datagen.models.perspectivefields import PerspectiveFieldsGravity  # noqa: E402,F401
from datagen.models.realesrgan import RealEsrganSuperRes  # noqa: E402,F401
from datagen.models.wildcamera import WildCameraIntrinsics  # noqa: E402,F401
from datagen.vlm.scoring import VlmScorer  # noqa: E402,F401  (written: entry points of older installs)
