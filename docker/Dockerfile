# allocgen worker / scheduler / build image: what a Dask worker and a build job need, no more: the base,
# `[build]` and `[s3]` (workers that read sources from and write shards to a bucket) pins of pyproject.toml, at the
# versions of requirements.lock (the same environment as `make`, less torch, CUDA and the test and lint tools).
# A training job installs `allocgen[torch]` elsewhere.
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/allocgen
COPY requirements.lock pyproject.toml README.md ./
COPY docker/extra_requirements.py ./docker/
RUN python docker/extra_requirements.py build s3 | pip install --no-cache-dir -c requirements.lock -r /dev/stdin
COPY allocgen ./allocgen
COPY pipeline ./pipeline
COPY storage ./storage
COPY schemas ./schemas
COPY workflows ./workflows
COPY tests/fixtures ./tests/fixtures
RUN pip install --no-cache-dir --no-deps -e .
# numba's kernel cache baked into the image (pipeline/__pycache__), compiled for a generic x86-64 CPU so
# the cache is valid on whatever host runs the container (numba keys entries by CPU name and features).
ENV NUMBA_CPU_NAME=generic
RUN python -m allocgen.pipeline.warmup
ENV PYTHONUNBUFFERED=1
CMD ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1"]
