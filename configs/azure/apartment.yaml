# NICE-SLAM's Apartment sequence (Azure Kinect, 1280x720), folder azure/apartment or Apartment/.
inherit_from: ../base.yaml
dataset:
  spec: azure/apartment
