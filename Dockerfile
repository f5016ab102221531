# Headless semslam image. CPU torch by default; for CUDA:
#   docker build --build-arg BASE_IMAGE=nvidia/cuda:12.6.3-cudnn-runtime-ubuntu24.04 \
#                --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 -t semslam:cuda .
# (a CUDA base must provide python3.11+ and pip; the torch wheels bring their own CUDA runtime).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    SEMSLAM_DATA=/data \
    SEMSLAM_CACHE=/runs/.cache \
    TORCH_SPEC=${TORCH_SPEC} \
    TORCH_INDEX=${TORCH_INDEX}

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

WORKDIR /opt/semslam
COPY . /opt/semslam
# The same install step as the README's Quick start; it also installs the Debian libraries that
# the ORB-SLAM3 binding links, as ldd reports them missing (their versions follow the base image).
RUN bash tools/install.sh && rm -rf /var/lib/apt/lists/*

VOLUME ["/data", "/runs"]
WORKDIR /runs
ENTRYPOINT ["semslam-app"]
CMD ["--output", "/runs/synthetic-room0"]
