# PACT serving image: the `pact` command with the project installed as `make install` does it
# (same dependency ranges, pinned by constraints.txt), CPU torch by default.
#
#   docker build -f docker/Dockerfile -t pact-serving .
#   GPU host: docker build -f docker/Dockerfile \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 \
#       --build-arg ORT_PACKAGE=onnxruntime-gpu -t pact-serving:cuda .
#   (BASE_IMAGE may be any Debian-based image with Python >= 3.11, e.g. one with CUDA drivers.)
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG ORT_PACKAGE=onnxruntime
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# Dependencies first, so a code change does not reinstall torch.
COPY pyproject.toml constraints.txt ./
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch>=2.4,<2.14" \
 && if [ "${ORT_PACKAGE}" != "onnxruntime" ]; then pip install -c constraints.txt "${ORT_PACKAGE}"; fi
COPY README.md ./
COPY pact/ pact/
COPY sim/ sim/
COPY model/ model/
COPY export/ export/
COPY server/ server/
COPY clients/ clients/
COPY loadtests/ loadtests/
RUN pip install -c constraints.txt '.[serve,train]'

FROM ${BASE_IMAGE} AS runtime
# `pact export --bf16` compiles C++ (AOTInductor) on the machine that will serve the bundle, so
# it runs in the container there: build with --build-arg WITH_CXX=1 to have g++ in the image.
ARG WITH_CXX=0
# Unpinned on purpose: bookworm's g++ moves with its security updates, a pinned version vanishes.
# hadolint ignore=DL3008
RUN if [ "${WITH_CXX}" = 1 ]; then \
      apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*; \
    fi
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PACT_BUNDLE=/bundle
RUN groupadd --system --gid 10001 pact \
 && useradd --system --uid 10001 --gid pact --home-dir /home/pact --create-home pact
COPY --from=build /opt/venv /opt/venv
# The default bundle is exported from the checked-in default model at build time; mount a
# volume on /bundle to serve your own.
RUN pact export --checkpoint "$(python -c 'import model, pathlib; print(pathlib.Path(model.__file__).parent / "default")')" \
       --out /bundle \
 && chown -R 10001:10001 /bundle
USER 10001:10001
WORKDIR /home/pact
VOLUME ["/bundle"]
# Zenoh (router/peer listen port) and the HTTP gateway.
EXPOSE 7447 8000
# Healthy = this container's own backbone announces its liveliness token (`pact serve health`);
# docker/compose.yaml sets each service's own role (head/policy, monitor, ...).
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
  CMD ["pact", "serve", "health", "backbone", "--connect", "tcp/127.0.0.1:7447"]
ENTRYPOINT ["pact"]
CMD ["--help"]
