"""Episode schema, LeRobotDataset readers/writers and robomimic HDF5 import."""

from sweet_pipeline.data.schema import Episode, EpisodeFormatError

__all__ = ["Episode", "EpisodeFormatError"]
