# sbw-can monitor as a container. The image runs `sbw-can monitor` as a non-root user.
# SocketCAN interfaces live in the host's network namespace, so share it:
#
#   docker build -t sbw-can .
#   docker run --rm --network host sbw-can                     # monitor on the host's vcan0
#   docker run --rm --network host sbw-can monitor -i socketcan -c can0
#   docker run --rm sbw-can demo --fault yaw-rate-bias           # no bus needed
FROM python:3.11-slim

RUN useradd --system --uid 10001 --create-home --home-dir /home/sbw sbw

WORKDIR /src
COPY pyproject.toml README.md ./
COPY firmware_model ./firmware_model
COPY sbw_can ./sbw_can
COPY dbc ./dbc
RUN pip install --no-cache-dir . && rm -rf /src

USER sbw
WORKDIR /home/sbw
# Compile the numba kernels once into the image, so a container starts in a second.
ENV NUMBA_CACHE_DIR=/home/sbw/.cache/numba
RUN sbw-can simulate --duration 2 > /dev/null

ENTRYPOINT ["sbw-can"]
CMD ["monitor", "-i", "socketcan", "-c", "vcan0"]
