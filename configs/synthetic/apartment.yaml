# The synthetic apartment: three rooms in a row (15 x 5 x 2.8 m) joined by doorways, 640x480,
# 900 frames on a 27 m closed walk through all of them; it spans three 5 m subspaces along x.
inherit_from: ../base.yaml
dataset:
  spec: synthetic/apartment
