"""Row models of every table (pydantic v2) and their Arrow schemas."""

from schemas.arrow import arrow_schema, columns_to_table, rows_to_table
from schemas.base import TABLES, Row, table_model
from schemas.candidates import (
    CandidateRow,
    FilterResultRow,
    ObjectPointsRow,
    RawCandidateRow,
    RotatedCandidateRow,
    TranslatedCandidateRow,
)
from schemas.core import (
    AnnotationRow,
    CategorySourceRow,
    ErrorRow,
    GTBox3D,
    ImageRow,
    ImageSourceRow,
    IngestBatchRow,
    Source,
    SourceName,
    SourceRow,
    StageRunRow,
    check_source_name,
)
from schemas.geometry import GeometryRow
from schemas.human import (
    AssignmentRow,
    BatchReviewRow,
    HumanSelectionRow,
    JudgementRow,
    TaskBatchRow,
    TaskRow,
)
from schemas.loads import BackendLoadRow
from schemas.priors import PriorOrigin, SizeClass, SizePriorRow  # noqa: F401
from schemas.sampling import SplitCategoryRow  # noqa: F401
from schemas.scoring import CandidateScoreRow, ScorerName
from schemas.selection import (
    Quality,
    SelectionHumanRow,
    SelectionMethod,
    SelectionPolicyRow,
    SelectionRow,
    SelectionSmallUpgradeRow,
    SelectionVlmRow,
    SplitRow,
)
from schemas.superres import SuperResRow

__all__ = [
    "AssignmentRow",
    "BatchReviewRow",
    "HumanSelectionRow",
    "JudgementRow",
    "Quality",
    "TaskBatchRow",
    "TaskRow",
    "SelectionMethod",
    "SelectionRow",
    "SelectionHumanRow",
    "SelectionPolicyRow",
    "SelectionSmallUpgradeRow",
    "SelectionVlmRow",
    "CandidateScoreRow",
    "ScorerName",
    "SplitRow",
    "CandidateRow",
    "FilterResultRow",
    "ObjectPointsRow",
    "RawCandidateRow",
    "RotatedCandidateRow",
    "TranslatedCandidateRow",
    "TABLES",
    "AnnotationRow",
    "BackendLoadRow",
    "CategorySourceRow",
    "ErrorRow",
    "GTBox3D",
    "GeometryRow",
    "ImageRow",
    "ImageSourceRow",
    "IngestBatchRow",
    "Row",
    "Source",
    "SourceName",
    "SourceRow",
    "check_source_name",
    "StageRunRow",
    "SuperResRow",
    "arrow_schema",
    "columns_to_table",
    "rows_to_table",
    "table_model",
]
