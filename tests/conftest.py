"""Shared fixtures: the real sample data in ../shared/data (skipped cleanly where absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
KITTI_SAMPLE = SHARED / "kitti_sample"
KITTI_SPLITS = SHARED / "kitti_splits"
SAV_SAMPLE = SHARED / "sav_sample"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real sample data not present at {path}")
    return path


@pytest.fixture
def kitti_root() -> Path:
    return _need(KITTI_SAMPLE)


@pytest.fixture
def kitti_splits_dir() -> Path:
    return _need(KITTI_SPLITS)


@pytest.fixture
def sav_root() -> Path:
    return _need(SAV_SAMPLE)


@pytest.fixture(scope="session")
def s3_bucket():
    """A real S3 endpoint on loopback: moto's standalone server, with a fresh bucket.

    The code under test sees only the standard AWS configuration (AWS_ENDPOINT_URL,
    credentials, region), exactly as it would with MinIO, R2 or S3.
    """
    import os
    import socket

    moto_server = pytest.importorskip("moto.server")
    boto3 = pytest.importorskip("boto3")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"]).create_bucket(Bucket="monobev")
        yield "s3://monobev"
    finally:
        server.stop()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# What `make test-fast` leaves out (`make test` runs everything). A module or test that
# spends most of its time training, killing processes or timing code says so itself
# (`pytestmark` or `@pytest.mark.slow`); what uses the S3 server is marked from its fixture.
def pytest_collection_modifyitems(config, items):
    for item in items:
        if {"s3_bucket", "stoppable_s3"} & set(getattr(item, "fixturenames", ())):  # a moto server behind them
            item.add_marker(pytest.mark.s3)
