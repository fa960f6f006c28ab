"""Model backends that are declared but not written yet: ``backends list`` shows them as
``not_implemented`` and choosing one is a clear "not implemented: ..." error at setup.

Each names the model of the WildDet3D-Data pipeline it stands for. They become real adapters
(with loading code for local checkpoints) in their own modules.
"""

from __future__ import annotations

from datagen.models.base import (
    CandidateGenerator,
    Scorer,
    SuperResBackend,
)

# The geometry models became real adapters; these names keep entry points written before that
# (``datagen.models.pending:MoGe2Depth``) resolving to them until the installed metadata is refreshed.
from datagen.models.moge2 import MoGe2Depth  # noqa: E402,F401
from datagen.models.perspectivefields import PerspectiveFieldsGravity  # noqa: E402,F401
from datagen.models.wildcamera import WildCameraIntrinsics  # noqa: E402,F401


class RealEsrganSuperRes(SuperResBackend):
    name = "realesrgan"
    description = "Real-ESRGAN x4 super-resolution; adapter not written yet"
    implemented = False


class InvSRSuperRes(SuperResBackend):
    name = "invsr"
    description = "InvSR diffusion super-resolution (paper); adapter not written yet"
    implemented = False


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
