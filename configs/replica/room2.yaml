# Replica room2 (NICE-SLAM layout, folder replica/room2 or Replica/room2; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/room2
