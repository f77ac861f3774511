# ftc-gcs in a container: the ground-station service (and the simulated vehicle) as an
# unprivileged user. Ports (docs/container.md): 14540/udp the service's MAVLink port,
# 7447/tcp its Zenoh endpoint, 8765/tcp the Foxglove live view, 14560/udp sim-vehicle's port.
# Every command listens on 127.0.0.1 unless told otherwise: in a container, give the
# addresses to publish, e.g. --listen udpin://0.0.0.0:14540 --zenoh-listen tcp/0.0.0.0:7447.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

COPY pyproject.toml README.md /src/
COPY config /src/config
COPY ftc_common /src/ftc_common
COPY gcs_service /src/gcs_service
COPY sim_vehicle /src/sim_vehicle
RUN pip install "/src[viz]" && rm -rf /src \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin ftc

USER ftc
WORKDIR /home/ftc

EXPOSE 14540/udp 7447/tcp 8765/tcp 14560/udp

ENTRYPOINT ["gcs-service"]
CMD ["--help"]
