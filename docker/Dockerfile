# Two images from one file (docs/deploy.md, "Images"); `make images` builds both.
#
#   pact-serving (target serving, the default): router, backbone, heads, monitor, gateway, health.
#       ONNX Runtime, Zenoh, NumPy, msgpack, FastAPI; no torch, no simulator
#       (docker/check_serving.py fails the build otherwise). Serves the default bundle, exported
#       in the train stage; mount a volume on /bundle to serve your own.
#   pact-train (target train): training, export, evaluation and the simulator, CPU torch.
#
#   docker build -f docker/Dockerfile --target train -t pact-train .
#   docker build -f docker/Dockerfile -t pact-serving .
#
# Build arguments:
#   BASE_IMAGE       any Debian-based image with python3 >= 3.11 and venv: python:3.11-slim-bookworm
#                    where a registry is reachable, docker/base.sh's debootstrap image where not.
#   TORCH_INDEX_URL  where CPU torch comes from (a torch wheel in docker/wheels/ wins).
#   ORT_PACKAGE      onnxruntime, or onnxruntime-gpu on a GPU host.
#   WITH_CXX=1       g++ in pact-train, which `pact export --bf16` (AOTInductor) compiles with.
# Build secret `ca`: a CA bundle for a TLS-inspecting proxy (docker/pip-install.sh uses it).
ARG BASE_IMAGE=docker.io/library/python:3.11-slim-bookworm

# The project's sources, once for both stages that install them.
FROM scratch AS source
COPY pyproject.toml constraints.txt README.md /src/
COPY pact/ /src/pact/
COPY sim/ /src/sim/
COPY model/ /src/model/
COPY export/ /src/export/
COPY server/ /src/server/
COPY clients/ /src/clients/
COPY loadtests/ /src/loadtests/

# The serving dependencies and the project, in a venv the serving image copies.
FROM ${BASE_IMAGE} AS serving-venv
ARG ORT_PACKAGE=onnxruntime
WORKDIR /src
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY docker/pip-install.sh /usr/local/bin/pip-install
COPY --from=source /src /src
# No bytecode here: the serving stage compiles what serving imports (below), not every module of
# every dependency (about 50 MB). Not needed to serve, so not shipped: pip and setuptools, the
# default model's training checkpoint (the image serves its export, /bundle), and ONNX Runtime's
# offline tools (quantization, transformer optimizers, format converters).
RUN --mount=type=secret,id=ca --mount=type=bind,source=docker/wheels,target=/wheels \
    pip-install --no-compile -c constraints.txt '.[serve]' \
 && if [ "${ORT_PACKAGE}" != onnxruntime ]; then \
      pip uninstall -y onnxruntime && pip-install --no-compile -c constraints.txt "${ORT_PACKAGE}"; \
    fi \
 && SITE=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') \
 && rm -rf "$SITE/model/default" "$SITE/onnxruntime/tools" "$SITE/onnxruntime/quantization" \
      "$SITE/onnxruntime/transformers" \
 && pip uninstall -y setuptools pip

# pact-train: everything, and the default bundle the serving image copies.
FROM ${BASE_IMAGE} AS train
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG WITH_CXX=0
# Unpinned on purpose: bookworm's g++ moves with its security updates, a pinned version vanishes.
# hadolint ignore=DL3008
RUN if [ "${WITH_CXX}" = 1 ]; then \
      apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*; \
    fi
WORKDIR /src
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1
COPY docker/pip-install.sh /usr/local/bin/pip-install
# torch first, so a code change does not reinstall it.
RUN --mount=type=secret,id=ca --mount=type=bind,source=docker/wheels,target=/wheels \
    if ls /wheels/torch-*.whl >/dev/null 2>&1; then pip-install /wheels/torch-*.whl; \
    else pip-install --index-url "${TORCH_INDEX_URL}" "torch>=2.4,<2.14"; fi
COPY --from=source /src /src
RUN --mount=type=secret,id=ca --mount=type=bind,source=docker/wheels,target=/wheels \
    pip-install -c constraints.txt '.[train,logs]'
RUN pact export --checkpoint "$(python -c 'import model, pathlib; print(pathlib.Path(model.__file__).parent / "default")')" \
      --out /bundle
RUN groupadd --system --gid 10001 pact \
 && useradd --system --uid 10001 --gid pact --home-dir /home/pact --create-home pact
USER 10001:10001
WORKDIR /home/pact
ENTRYPOINT ["pact"]
CMD ["--help"]

FROM ${BASE_IMAGE} AS serving
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PACT_BUNDLE=/bundle
RUN groupadd --system --gid 10001 pact \
 && useradd --system --uid 10001 --gid pact --home-dir /home/pact --create-home pact
COPY --from=serving-venv /opt/venv /opt/venv
COPY --from=train --chown=10001:10001 /bundle /bundle
COPY docker/check_serving.py /opt/pact/check_serving.py
# The check imports every serving module, so it also writes the bytecode those modules start from.
RUN python /opt/pact/check_serving.py
USER 10001:10001
WORKDIR /home/pact
VOLUME ["/bundle"]
# Zenoh (router/peer listen port), the HTTP gateway and the monitor's metrics.
EXPOSE 7447 8000 9464
# Healthy = this container's own backbone announces its liveliness token (`pact serve health`);
# docker/compose.yaml sets each service's own role (head/policy, monitor, ...).
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
  CMD ["pact", "serve", "health", "backbone", "--connect", "tcp/127.0.0.1:7447"]
ENTRYPOINT ["pact"]
CMD ["--help"]
