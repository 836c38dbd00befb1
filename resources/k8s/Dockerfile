# The user-code image of the Kubernetes deployment (resources/k8s/values.yaml): the project with its pinned
# packages and EGL for offscreen MuJoCo rendering. Weights are not baked in: they live on the shared volume.
# docker build -f resources/k8s/Dockerfile -t registry.example.com/sweet-pipeline:latest .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri \
    libosmesa6 git && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/sweet
COPY pyproject.toml README.md ./
COPY sweet_pipeline sweet_pipeline
COPY assets assets
COPY resources resources
COPY workspace.yaml ./
RUN pip install --no-cache-dir -e .
ENV MUJOCO_GL=egl
