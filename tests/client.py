"""The test client as a local program uses the API: to 127.0.0.1, and JSON on every
request (the guard refuses state changes that are not JSON, and unknown Host names)."""

from fastapi import FastAPI
from fastapi.testclient import TestClient


def local_client(app: FastAPI) -> TestClient:
    return TestClient(app, base_url="http://127.0.0.1", headers={"content-type": "application/json"})
