# Replica office0 (NICE-SLAM layout, folder replica/office0 or Replica/office0; camera from default.yaml).
inherit_from: default.yaml
dataset:
  spec: replica/office0
