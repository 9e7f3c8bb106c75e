# lptpipe CPU image by default. For a GPU image, pass a CUDA base with Python 3.11+ and a CUDA torch:
#   docker build --build-arg BASE_IMAGE=nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04 \
#                --build-arg TORCH_SPEC="torch==2.5.1 --index-url https://download.pytorch.org/whl/cu124" -t lptpipe:cuda .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 NUMBA_CACHE_DIR=/tmp/numba-cache

RUN if ! command -v python3 >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends python3 python3-pip python3-venv && \
      rm -rf /var/lib/apt/lists/*; \
    fi
RUN python3 -m venv /opt/lptpipe
ENV PATH=/opt/lptpipe/bin:$PATH

# torch first, so that installing lptpipe keeps this build instead of pulling another one.
RUN pip install ${TORCH_SPEC}

WORKDIR /src
COPY pyproject.toml README.md ./
COPY lptpipe ./lptpipe
COPY stages ./stages
COPY manifests ./manifests
RUN pip install . && lptpipe --help >/dev/null

WORKDIR /work
ENTRYPOINT ["lptpipe"]
CMD ["--help"]
