# Replica room1 (NICE-SLAM layout, folder replica/room1 or Replica/room1; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/room1
