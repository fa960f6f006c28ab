"""Model backends that are declared but not written yet: ``backends list`` shows them as
``not_implemented`` and choosing one is a clear "not implemented: ..." error at setup.

Each names the model of the WildDet3D-Data pipeline it stands for. They become real adapters
(with loading code for local checkpoints) in their own modules.
"""

from __future__ import annotations

from datagen.models.base import (
    CandidateGenerator,
    Scorer,
)

# The geometry and super-resolution models became real adapters; these names keep entry points written
# before that (``datagen.models.pending:MoGe2Depth``) resolving to them until the installed metadata is
# refreshed.
from datagen.models.invsr import InvSRSuperRes  # noqa: E402,F401
from datagen.models.moge2 import MoGe2Depth  # noqa: E402,F401
from datagen.models.perspectivefields import PerspectiveFieldsGravity  # noqa: E402,F401
from datagen.models.realesrgan import RealEsrganSuperRes  # noqa: E402,F401
from datagen.models.wildcamera import WildCameraIntrinsics  # noqa: E402,F401


class Sam3dGenerator(CandidateGenerator):
    name = "sam3d"
    description = "SAM-3D candidates (paper); adapter not written yet"
    implemented = False


class Mood3dGenerator(CandidateGenerator):
    name = "3dmood"
    description = "3D-MOOD candidates (paper); adapter not written yet"
    implemented = False


class DetAny3dGenerator(CandidateGenerator):
    name = "detany3d"
    description = "DetAny3D candidates (paper); adapter not written yet"
    implemented = False


class LabelAny3dGenerator(CandidateGenerator):
    name = "labelany3d"
    description = "LabelAny3D candidates (paper); adapter not written yet"
    implemented = False


class VlmScorer(Scorer):
    name = "vlm"
    description = "six-criteria VLM scoring (paper: fine-tuned Molmo2); not written yet"
    implemented = False
