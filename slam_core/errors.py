"""Errors of polyslam's pure-computation layer.

    PolyslamError
     ├── InputFileError (ValueError)   a config or world file is malformed: file, key, problem
     │    ├── ConfigError              slam configuration (slam_core.config)
     │    └── WorldError               simulated world (mock_hw.world)
     ├── WireFormatError (ValueError)  a team message is malformed (slam_core.team.wire)
     ├── SnapshotError                 a filter snapshot is corrupt or foreign (slam_core.snapshot)
     ├── MapFullError (RuntimeError)   the landmark store holds L_max landmarks already
     └── FilterDivergedError (RuntimeError)
"""

from __future__ import annotations


class PolyslamError(Exception):
    """Root of polyslam's own exceptions."""


class InputFileError(PolyslamError, ValueError):
    """A user-supplied file is malformed; the message names file, key and problem."""


class ConfigError(InputFileError):
    """A SLAM configuration value is missing, mistyped or out of range."""


class MapFullError(PolyslamError, RuntimeError):
    """No free landmark slot: the preallocated store holds ``L_max`` landmarks."""


class FilterDivergedError(PolyslamError, RuntimeError):
    """The predicted pose covariance exceeded ``K * ||P0||`` (paper, Section 3.1)."""
