# Base configuration: every other config inherits from this file (directly or through another).
# Each section's defaults live in its dataclass (semslam/<package>/config.py); values here override them.
device: auto
seed: 0
dataset:
  spec: synthetic/room0
tracking:
  backend: orbslam3
mapping:
  profile: auto
viewer:
  mode: save
