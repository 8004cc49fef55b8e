"""A schemathesis run over the OpenAPI spec of a real server: no generated request may get a 5xx answer."""

from __future__ import annotations

import io

import httpx
import numpy as np
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from test_service_support import Server, street_scan

from lidarplace.service.auth import create_api_key


def test_no_generated_request_gets_a_5xx(tmp_path):
    data = tmp_path / "var"
    key = create_api_key(data, "schemathesis")
    with Server(data, max_body_bytes="200000") as server:
        buffer = io.BytesIO()
        np.save(buffer, street_scan(0, 500))
        headers = {"x-api-key": key}
        # the first place loads the encoder's weights: seconds when other work shares the cores (httpx waits 5 s)
        assert httpx.post(f"{server.url}/v1/databases", json={"name": "k"}, headers=headers,
                          timeout=60).status_code == 201
        assert httpx.post(f"{server.url}/v1/databases/k/places", params={"session": "s", "frame": 0},
                          content=buffer.getvalue(), headers=headers, timeout=60).status_code == 201
        schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 15
        statuses = set()

        for operation in operations:
            # schemathesis' own pytest plugin does not load under this pytest, so each operation gets a
            # hypothesis test of its own; derandomised, so a failure repeats
            @given(case=operation.as_strategy())
            @settings(max_examples=15, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck))
            def no_server_error(case):
                response = case.call_and_validate(base_url=server.url, headers=headers, checks=[not_a_server_error],
                                                  timeout=60)
                statuses.add(response.status_code)

            no_server_error()
    assert {200, 201, 404, 422} <= statuses, statuses  # the generated requests reached the handlers
