# The embedded default dataset: a furnished 6.4 x 5.2 x 3 m room, 640x480, 300 frames on a closed
# orbit (generated on first use into $SEMSLAM_CACHE/synthetic; see semslam/data/synthetic.py).
inherit_from: ../base.yaml
dataset:
  spec: synthetic/room0
