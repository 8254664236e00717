# GWM-VLA stack on a CUDA runtime base: the same uv.lock as every other machine (data, training, sim).
# Build: docker build -t gwm-vla .   Run: docker run --gpus all -v $PWD/data:/data gwm-vla pipeline inspect /data/ds
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive \
    UV_LINK_MODE=copy \
    UV_PYTHON=python3.12 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl

RUN apt-get update && apt-get install -y --no-install-recommends \
        python3 python3-pip ca-certificates git \
        libegl1 libgl1 libgles2 libglvnd0 libosmesa6 ffmpeg \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m pip install --break-system-packages --no-cache-dir uv

WORKDIR /opt/gwm-vla
COPY pyproject.toml uv.lock .python-version ./
RUN uv sync --locked --no-install-project
COPY . .
RUN uv sync --locked
ENV PATH="/opt/gwm-vla/.venv/bin:$PATH"
CMD ["pipeline", "--help"]
