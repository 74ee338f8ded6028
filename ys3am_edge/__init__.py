"""ys3am-edge: perception-and-targeting runtime of a selective green-asparagus harvester."""

__version__ = "0.1.0"
