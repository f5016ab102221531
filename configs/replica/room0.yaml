# Replica room0 (NICE-SLAM layout, folder replica/room0 or Replica/room0; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/room0
