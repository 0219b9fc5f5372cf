# SmolVLA Playground: the app on 0.0.0.0:8080, offscreen MuJoCo rendering through EGL (Mesa),
# run as the unprivileged user `playground` (uid 10001), never as root.
#   docker build -t smolvla-playground .
#   docker run --rm -p 8080:8080 -v "$PWD/data:/data" smolvla-playground
# The data volume must be writable by uid 10001 (`sudo chown 10001 data`, or run with
# `--user "$(id -u):$(id -g)"`). Serving beyond loopback needs a teacher passcode: without one
# the app generates one and prints it (the only passcode it ever prints). To give your own,
# keep it out of `docker inspect` and the logs with a file:
#   docker run ... -v "$PWD/passcode.txt:/run/secrets/teacher_passcode:ro" \
#       -e SMOLVLA_TEACHER_PASSCODE_FILE=/run/secrets/teacher_passcode smolvla-playground
# (`-e SMOLVLA_TEACHER_PASSCODE=...` works too; a given passcode is never printed.)
FROM python:3.12-slim-bookworm

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libegl-mesa0 \
      libgl1-mesa-dri libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    HF_HUB_OFFLINE=0 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1

WORKDIR /opt/playground
COPY requirements.lock pyproject.toml README.md ./
RUN pip install -r requirements.lock
COPY app ./app
COPY policy ./policy
COPY scenes ./scenes
COPY web ./web
RUN pip install --no-deps -e .

# The code stays root-owned and read-only to the app; it writes only /data and its home
# (the tiny-SmolVLM build cache, the Hugging Face cache).
RUN groupadd --gid 10001 playground \
 && useradd --uid 10001 --gid playground --create-home --home-dir /home/playground \
      --shell /usr/sbin/nologin playground \
 && mkdir -p /data \
 && chown playground:playground /data
ENV HOME=/home/playground
USER playground:playground

VOLUME /data
EXPOSE 8080
CMD ["smolvla-playground", "serve", "--host", "0.0.0.0", "--port", "8080", "--data-dir", "/data"]
