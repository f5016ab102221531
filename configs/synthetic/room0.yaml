inherit_from: ../base.yaml
dataset:
  spec: synthetic/room0
