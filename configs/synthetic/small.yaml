# The small synthetic room (same room and path as room0, 320x240, 60 frames): fast, for tests.
inherit_from: ../base.yaml
dataset:
  spec: synthetic/small
