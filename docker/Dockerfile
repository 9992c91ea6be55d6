# syntax=docker/dockerfile:1
# OccProphet: Ray + a CUDA torch build + the project, running as the base image's user `ray`.
# Build from the repository root (docker/Dockerfile.dockerignore trims the context):
#   GPU: docker build -f docker/Dockerfile -t occprophet:ray2.60.0-py311-cu128 .
#   CPU: docker build -f docker/Dockerfile -t occprophet:ray2.60.0-py311-cpu \
#          --build-arg RAY_TAG=2.60.0-py311-cpu \
#          --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu .

# The Ray version here must equal spec.rayVersion in docker/kuberay/ (tests/test_deploy.py checks).
# Check Docker Hub (rayproject/ray tags) for the exact CUDA suffix published for this release
# (-gpu only aliases one -cuXXX); keep TORCH_INDEX_URL on the same CUDA version.
ARG RAY_TAG=2.60.0-py311-cu128
FROM rayproject/ray:${RAY_TAG}

ARG RAY_TAG
ARG TORCH_VERSION=2.14.1
ARG TORCHVISION_VERSION=0.29.1
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128

ENV PYTHONUNBUFFERED=1

# /shared (checkpoints, MLflow artifacts) exists and belongs to `ray` in the image, so a fresh
# named volume mounted there inherits that owner instead of root; the working directory is
# made here too because WORKDIR may create it as root and `pip install .` writes into it.
USER root
RUN mkdir -p /shared /home/ray/occprophet && chown ray:users /shared /home/ray/occprophet
USER ray
WORKDIR /home/ray/occprophet

# The base image has Ray but no torch. Install the CUDA build first so the project's `torch>=`
# bound is already met and pip never swaps in another wheel; the constraints file then keeps
# every later install from moving torch, torchvision or the image's Ray.
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" \
        "torch==${TORCH_VERSION}" "torchvision==${TORCHVISION_VERSION}" \
 && printf 'torch==%s\ntorchvision==%s\nray==%s\n' \
        "${TORCH_VERSION}" "${TORCHVISION_VERSION}" "${RAY_TAG%%-*}" > /home/ray/constraints.txt

# Dependencies from pyproject.toml alone: editing the source does not re-run this layer.
COPY --chown=ray:users pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p['optional-dependencies']['server']))" > /tmp/requirements.txt \
 && pip install --no-cache-dir -c /home/ray/constraints.txt -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# The source last. jobs/ and tune_spaces/ stay in the working directory: Ray Jobs and KubeRay
# entrypoints run `python jobs/<x>.py tune_spaces/<y>.yaml` relative to it.
COPY --chown=ray:users README.md ./
COPY --chown=ray:users occprophet ./occprophet
COPY --chown=ray:users jobs ./jobs
COPY --chown=ray:users tune_spaces ./tune_spaces
RUN pip install --no-cache-dir -c /home/ray/constraints.txt ".[server,gpu]" \
 && rm -rf build occprophet.egg-info

CMD ["occprophet", "presets"]
