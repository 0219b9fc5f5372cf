# SmolVLA Playground: the app on 0.0.0.0:8080, offscreen MuJoCo rendering through EGL (Mesa).
#   docker build -t smolvla-playground .
#   docker run --rm -p 8080:8080 -v "$PWD/data:/data" smolvla-playground
FROM python:3.12-slim-bookworm

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libegl-mesa0 \
      libgl1-mesa-dri libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    HF_HUB_OFFLINE=0 \
    PIP_NO_CACHE_DIR=1

WORKDIR /opt/playground
COPY requirements.lock pyproject.toml README.md ./
RUN pip install -r requirements.lock
COPY app ./app
COPY policy ./policy
COPY scenes ./scenes
COPY web ./web
RUN pip install --no-deps -e .

VOLUME /data
EXPOSE 8080
CMD ["smolvla-playground", "serve", "--host", "0.0.0.0", "--port", "8080", "--data-dir", "/data"]
