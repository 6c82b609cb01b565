"""The public API: names exported by `bev_connector`, and `from bev_connector import attach` stays light."""

from __future__ import annotations

import json
import subprocess
import sys

import bev_connector

PUBLIC = ("attach", "BevInjectedModel", "BevConnectorConfig", "BevInjectionConnector", "BevConnectorOutput")


def test_public_names_are_exported():
    assert set(PUBLIC) <= set(bev_connector.__all__)
    for name in bev_connector.__all__:
        assert getattr(bev_connector, name) is not None
    from bev_connector.injection import BevInjectedModel, attach
    from bev_connector.modeling_bev_connector import BevInjectionConnector

    assert (bev_connector.attach, bev_connector.BevInjectedModel) == (attach, BevInjectedModel)
    assert bev_connector.BevInjectionConnector is BevInjectionConnector


def test_importing_attach_imports_no_simulator():
    code = (
        "import json, sys; from bev_connector import attach; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('mitsuba', 'drjit', 'sionna', 'matplotlib', 'datasets') or m.startswith('bev_connector.sim'))))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
