# The README's first command, in a container. Inside it the servers must listen on all
# interfaces to be reachable through the published ports; outside, the default is 127.0.0.1.
FROM python:3.11-slim-bookworm
WORKDIR /app
COPY . .
RUN python3 -m venv .venv && .venv/bin/pip install --no-cache-dir -e .
# The structured SDP solver (`[controller] solver = "structured"`) compiled into the image
# (numba's cache in sim/__pycache__): a run that asks for it does not spend a minute on it.
RUN .venv/bin/formation-sim warm
EXPOSE 8000 8080
CMD [".venv/bin/formation-sim", "serve", "--host", "0.0.0.0"]
