"""Typed errors of biloc_core. The library raises these and never prints; only the CLI maps them to exit codes
and only the ROS node logs them. Messages say what was expected and what was found."""

from __future__ import annotations


class BilocError(Exception):
    """Base class of every error biloc_core raises on purpose."""


class PointCloudError(BilocError, ValueError):
    """A PointCloud2 (fields, sizes, bytes) that cannot be decoded as described."""


class ProjectionError(BilocError, ValueError):
    """Projection settings or inputs that make no valid range image."""


class BagError(BilocError):
    """A bag that cannot be opened, read or written."""


class TopicError(BagError, KeyError):
    """A topic that is missing or has the wrong type; the message lists what the bag has."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


class PoseError(BilocError, ValueError):
    """Poses that cannot be interpolated or transformed as asked (gaps, bad quaternions, missing frames)."""


class CacheError(BilocError):
    """A frame cache that is missing, incomplete or inconsistent with its settings."""


class ConfigError(BilocError, ValueError):
    """A configuration value or file that does not fit the schema."""


class ModelFileError(BilocError):
    """A model or checkpoint file that is missing, corrupt or of an unknown layout."""


class DatasetError(BilocError):
    """A raw dataset (Oxford, NCLT) whose layout or records are not as documented."""


class KernelError(BilocError, ValueError):
    """A bit-kernel call with operands of the wrong shape or dtype, or a dispatch path this CPU or build cannot run."""


class ExperimentError(BilocError):
    """An experiment plan cannot go on (a failed pilot check, an unknown run, missing results)."""
