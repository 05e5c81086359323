# distmocap in a container: the `distmocap` command, the package and the named configs.
#
#   docker build -t distmocap .
#   docker run --rm distmocap run --config configs/demo.toml
#
# docker-compose.yml uses this image for a capture step, a keys step, three workers and a
# coordinator (README, "Several machines: docker-compose").
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

# The package only (no test extra); numpy, scipy, numba and pyzmq come as wheels, no compiler.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY distmocap/ distmocap/
RUN pip install . && rm -rf /src

# Compile the numba kernels into the image (NUMBA_CACHE_DIR) so that no container pays the
# compilation (about 20 s) when it starts; any user id may read and extend the cache.
RUN python -c "from distmocap.runtime.forkserver import warm_kernels; warm_kernels()" \
    && chmod -R a+rwX /tmp/numba-cache

# Configs are read relative to the working folder: `--config configs/demo.toml`.
WORKDIR /app
COPY configs/ configs/

# A non-root user. /data (the capture volume) and /results (the results bind mount) belong to
# it, so a fresh named volume mounted on /data is writable by it. NUMBA_CACHE_DIR lies in /tmp,
# so the compiled kernels can be cached under any user id (docker-compose.yml's `user:`).
RUN useradd --create-home --uid 1000 --user-group distmocap \
    && mkdir -p /data /results \
    && chown distmocap:distmocap /data /results
USER distmocap

ENTRYPOINT ["distmocap"]
CMD ["--help"]
