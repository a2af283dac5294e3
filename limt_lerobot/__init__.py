"""LIMT (language-informed multi-task visual world models) for LeRobot."""

__version__ = "0.1.0"
