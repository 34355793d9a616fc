"""The library's exceptions: every error a user can cause is a ``CaeloError`` with a one-line message."""


class CaeloError(Exception):
    """Base class. The CLI prints ``str(err)`` on one line and exits non-zero."""


class ConfigError(CaeloError):
    """An unknown config key, a bad value, or an unreadable config file."""


class DatasetError(CaeloError):
    """A missing or malformed KITTI file (root, sequence, velodyne folder, .bin, calib, poses)."""


class PoseFileError(DatasetError):
    """A pose file (KITTI or TUM) with a wrong column count, bad numbers or a wrong length."""


class WeightsError(CaeloError):
    """A weights file that is missing or does not fit the network's architecture."""


class GeometryError(CaeloError, ValueError):
    """Invalid geometric input: non-SE(3) matrices, NaNs, too few poses, unknown graph keys."""


class OutputError(CaeloError):
    """An output place that cannot be written, or that holds what caelo-graph did not create."""
