# Any Azure Kinect recording in the Apartment layout (azure/<scene>): color/, depth/,
# scene/trajectory.log, optional intrinsic.json (else the Azure Kinect 1280x720 defaults).
inherit_from: ../base.yaml
dataset:
  spec: azure/apartment
