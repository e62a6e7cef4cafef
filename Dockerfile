# DMIN-serve: the HTTP service with the bundled model (base install only: no torch).
# Build: docker build -t dmin-serve .   Run: docker run -p 8000:8000 dmin-serve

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
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN useradd --create-home --uid 10001 dmin
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
USER dmin
WORKDIR /home/dmin
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"
CMD ["dmin", "serve", "--host", "0.0.0.0"]
