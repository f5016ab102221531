# Replica office1 (NICE-SLAM layout, folder replica/office1 or Replica/office1; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/office1
