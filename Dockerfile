# The image every skyfuse container of docker-compose.yml runs: the project installed as pyproject.toml
# defines it (its dependencies, not the test extra), the examples for the paths the commands name, and
# the system libraries open3d loads that python:slim lacks. Build: docker build -t skyfuse:0.1.0 .
FROM python:3.11-slim-bookworm

# open3d's libOpen3D links libusb-1.0, libudev, and libGL/libEGL (with X11) even for headless use.
RUN apt-get update -qq \
    && apt-get install -y -qq --no-install-recommends libusb-1.0-0 libudev1 libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /skyfuse
COPY pyproject.toml README.md ./
COPY tst tst
COPY delegation delegation
COPY agents agents
COPY mapping mapping
COPY registration registration
COPY services services
RUN pip install --no-cache-dir . && rm -rf build *.egg-info
COPY examples examples

# Not root; the volumes' mount points exist owned by this user, so named volumes start writable by it.
RUN useradd --create-home --uid 1000 skyfuse && mkdir -p /data/missions /data/maps /robot \
    && chown skyfuse:skyfuse /data/missions /data/maps /robot
USER skyfuse
ENTRYPOINT []
CMD ["skyfuse", "--help"]
