# One image for every ncs-cosim process (scheduler, plant, controller, recorder, ncs router).
# docker-compose.yml builds it as ncs-cosim:0.1.0 and starts one container per process.
# The dependencies are those of pyproject.toml (its pins: eclipse-zenoh==1.10.2, ...),
# installed from it, so the image and a development venv run the same versions.
FROM python:3.11.7-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# dependencies first (a layer that changes only with pyproject.toml), then the code
COPY pyproject.toml README.md ./
COPY schemas/ schemas/
COPY dynamics/ dynamics/
COPY bus/ bus/
COPY plant_node/ plant_node/
COPY controller_node/ controller_node/
COPY scheduler/ scheduler/
COPY ncs/ ncs/
RUN pip install .

COPY scenarios/ scenarios/
COPY config/ config/

# not root: the processes need no privilege; /app/runs is where the recorder writes (mounted)
RUN useradd --create-home --uid 1000 ncs && mkdir -p /app/runs && chown ncs:ncs /app/runs
USER ncs

CMD ["ncs", "--help"]
