# A Ray node image with skydrop: the `skydrop` binary on PATH (/usr/local/bin/skydrop, the same
# path on every node, which is what `python -m skydrop.sweep` hands its tasks) and the Python
# package (`skydrop`, `skydrop.gym`, `skydrop.sweep`) installed into Ray's Python. The shipped
# models are built into the binary.
#
#   docker build -f docker/Dockerfile -t skydrop-ray .
#   (head)   docker run ... skydrop-ray ray start --head --block
#   (worker) docker run ... skydrop-ray ray start --address=HEAD:6379 --block
#   ray job submit --address http://HEAD:8265 --working-dir . -- \
#       python -m skydrop.sweep sweeps/ablation.toml --out /shared/ablation
#
# The build stage is the Ray image itself (Ubuntu 22.04), so the binary links against the glibc
# it runs with. Only crates.io and PyPI are needed besides rustup; no system -dev packages.
ARG RAY_IMAGE=rayproject/ray:2.61.0-py311-cpu

FROM ${RAY_IMAGE} AS build
USER root
RUN apt-get update && apt-get install -y --no-install-recommends build-essential curl ca-certificates \
    && rm -rf /var/lib/apt/lists/*
RUN curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal
ENV PATH=/root/.cargo/bin:${PATH}
WORKDIR /src
COPY . .
RUN cargo build --release --bin skydrop \
    && pip wheel --no-deps -w /wheels ./python

FROM ${RAY_IMAGE}
COPY --from=build /src/target/release/skydrop /usr/local/bin/skydrop
COPY --from=build /wheels /tmp/wheels
RUN pip install --no-cache-dir /tmp/wheels/*.whl && sudo rm -rf /tmp/wheels
