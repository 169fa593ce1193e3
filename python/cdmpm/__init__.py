"""cdmpm: model-plant mismatch detection for cross-directional processes from routine closed-loop data."""

from . import (
    alignment,
    cluster,
    convert,
    datasets,
    detectors,
    features,
    fleet,
    grid,
    io,
    reference,
    scenarios,
    votes,
    windows,
)
from .alignment import AlignmentEstimate, AlignmentFeatures
from .detectors import Calibration, GaussianModel, OneClassModel, PartDetector
from .errors import CdmpmError, DataError, DimensionError, NotIdentifiableError, ParameterError
from .features import FeatureMap, NoiseFeatures, SpatialFeatures, TemporalFeatures, register_part
from .identify import ClosedLoopIdentifier, Diagnostics, IdentificationResult, Regularization, identify
from .model import (
    CDProcess,
    NoiseModel,
    SpatialParams,
    basis_matrices,
    knots_to_matrix,
    mapped_centres,
    pole_from_time_constant,
    response_matrix,
    spatial_knots,
    spatial_response,
    uniform_centres,
    zone_centres,
)
from .monitor import MismatchMonitor
from .mpc import CDMPC, MPCConfig
from .report import MonitorReport
from .simulate import PlantChange, PlantHistory, Realism, SimulationResult, SolverStats, simulate
from .stream import StreamState
from .validation import compare, resid
from .votes import VoteRule, VoteState
from .windows import WindowIdentifier

__version__ = "0.2.0"

__all__ = [
    "AlignmentEstimate",
    "AlignmentFeatures",
    "alignment",
    "mapped_centres",
    "CDProcess",
    "ClosedLoopIdentifier",
    "Diagnostics",
    "IdentificationResult",
    "Regularization",
    "identify",
    "CdmpmError",
    "DataError",
    "DimensionError",
    "NoiseModel",
    "NotIdentifiableError",
    "ParameterError",
    "SpatialParams",
    "basis_matrices",
    "knots_to_matrix",
    "pole_from_time_constant",
    "response_matrix",
    "spatial_knots",
    "spatial_response",
    "uniform_centres",
    "zone_centres",
    "CDMPC",
    "MPCConfig",
    "PlantChange",
    "PlantHistory",
    "Realism",
    "SimulationResult",
    "SolverStats",
    "cluster",
    "convert",
    "datasets",
    "fleet",
    "detectors",
    "grid",
    "io",
    "reference",
    "scenarios",
    "simulate",
    "MismatchMonitor",
    "MonitorReport",
    "OneClassModel",
    "GaussianModel",
    "Calibration",
    "FeatureMap",
    "NoiseFeatures",
    "PartDetector",
    "SpatialFeatures",
    "StreamState",
    "TemporalFeatures",
    "VoteRule",
    "VoteState",
    "WindowIdentifier",
    "compare",
    "resid",
    "features",
    "register_part",
    "votes",
    "windows",
]
