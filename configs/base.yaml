# Base configuration: every other config inherits from this file (directly or through another).
# Each section's defaults live in its dataclass (semslam/<package>/config.py, semslam/config/);
# a value belongs here only where the whole project should differ from those defaults.
