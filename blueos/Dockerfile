# bluerov-companion as a BlueOS extension: the same `rov-companion run` as the systemd unit, with
# its config, compiled-code cache and logs in /usr/blueos/extensions/bluerov-companion on the host.
#
# platforms: linux/arm64, linux/arm/v7 (BlueOS keeps only the linux/arm* manifests), linux/amd64 (a laptop)
# Build from the repository's top (README, "On BlueOS"):
#   docker buildx build --platform linux/arm64,linux/arm/v7,linux/amd64 -f blueos/Dockerfile \
#       -t <registry>/bluerov-companion:0.1.0 --push .
FROM python:3.11-slim-bookworm

# gcc compiles the NMPC, allocation and filter code on the first start (cached under cache/)
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md /app/
COPY requirements /app/requirements
COPY companion /app/companion
COPY sitl /app/sitl
COPY config /app/config
COPY blueos/entrypoint.sh /app/blueos/entrypoint.sh
# the lean vehicle install: no Rerun viewer, no Matplotlib (requirements/desktop.txt)
RUN pip install --no-cache-dir -r /app/requirements/vehicle.txt \
    && pip install --no-cache-dir --no-deps /app && chmod +x /app/blueos/entrypoint.sh

ENV ROV_EXTENSION_DIR=/usr/blueos/extensions/bluerov-companion \
    ROV_SHIPPED_CONFIG=/app/config \
    PYTHONUNBUFFERED=1

LABEL version="0.1.0"
LABEL permissions='{"ExposedPorts": {"8420/tcp": {}}, "HostConfig": {"NetworkMode": "host", "Binds": ["/usr/blueos/extensions/bluerov-companion:/usr/blueos/extensions/bluerov-companion"], "CpuPeriod": 100000, "CpuQuota": 100000, "Memory": 1073741824, "MemorySwap": 1073741824, "RestartPolicy": {"Name": "unless-stopped"}}}'
LABEL authors='[{"name": "bluerov-companion developers", "email": "bluerov-companion@users.noreply.github.com"}]'
LABEL company='{"about": "NMPC + L1 trajectory tracking for the BlueROV2 Heavy", "name": "bluerov-companion", "email": "bluerov-companion@users.noreply.github.com"}'
LABEL readme="https://raw.githubusercontent.com/bluerov-companion/bluerov-companion/main/README.md"
LABEL links='{"website": "https://github.com/bluerov-companion/bluerov-companion", "support": "https://github.com/bluerov-companion/bluerov-companion/issues"}'
LABEL type="tool"
LABEL tags='["autopilot", "navigation", "control", "mavlink"]'
LABEL requirements="core >= 1.1"

ENTRYPOINT ["/app/blueos/entrypoint.sh"]
