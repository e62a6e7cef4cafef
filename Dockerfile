# DMIN-serve: the HTTP service with the bundled model (no torch), with the compiled kernels (the
# jit extra, numba). Build: docker build -t dmin-serve .   Run: docker run -p 8000:8000 dmin-serve
# The kernels are compiled here, for any x86-64 CPU (NUMBA_CPU_NAME=generic), into a folder of
# the image; at start the service copies them into NUMBA_CACHE_DIR, which numba needs writable
# (DMIN_JIT_CACHE_SEED; the root filesystem may be read-only), and loads them instead of
# compiling in every new container. DMIN_JIT=false runs the numpy functions without loading numba.

FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY dmin ./dmin
COPY motion ./motion
COPY ik ./ik
COPY evaluation ./evaluation
COPY service ./service
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 NUMBA_CPU_NAME=generic \
    NUMBA_CACHE_DIR=/tmp/numba DMIN_JIT_CACHE_SEED=/opt/dmin/numba
RUN useradd --create-home --uid 10001 dmin
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir "$(ls /wheels/*.whl)[jit]" && rm -rf /wheels
RUN NUMBA_CACHE_DIR=/opt/dmin/numba python -c "from dmin.motion import jit; assert jit.enable()"
USER dmin
WORKDIR /home/dmin
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"
CMD ["dmin", "serve", "--host", "0.0.0.0"]
