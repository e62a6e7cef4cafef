"""deploy/k8s: the kustomization renders (base and the example overlay), every object is valid
against the Kubernetes schemas (kubernetes-validate, bundled: no network), and the manifests
agree with the service they deploy: the probes' routes, the token's variable, the image's user,
the DMIN_* names, and a termination grace that covers the server's SIGTERM drain.

Rendering uses ``kubectl kustomize`` where kubectl exists; the small renderer below (the
kustomize features the manifests use, nothing more) covers machines without it, and is checked
against kubectl where both exist.
"""

from __future__ import annotations

import argparse
import copy
import re
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip("yaml")
kubernetes_validate = pytest.importorskip("kubernetes_validate")

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
BASE = K8S / "base"
OVERLAY = K8S / "overlays" / "example"
# The oldest schema set the package bundles, and the newest.
VERSIONS = ("1.25.0", kubernetes_validate.latest_version())

Doc = dict[str, Any]


# ---------------------------------------------------------------- rendering


def _pointer(path: str) -> list[str]:
    return [p.replace("~1", "/").replace("~0", "~") for p in path.lstrip("/").split("/")]


def _json_patch(doc: Doc, ops: list[Doc]) -> None:
    """RFC 6902 add / replace / remove, as kustomize's inline patches use them."""
    for op in ops:
        *parents, last = _pointer(op["path"])
        node: Any = doc
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if op["op"] in ("add", "replace"):
            value = copy.deepcopy(op["value"])
            if isinstance(node, list):
                if last == "-":
                    node.append(value)
                elif op["op"] == "add":
                    node.insert(int(last), value)
                else:
                    node[int(last)] = value
            else:
                assert op["op"] == "add" or last in node, op
                node[last] = value
        elif op["op"] == "remove":
            del node[int(last) if isinstance(node, list) else last]
        else:
            raise AssertionError(f"the test's renderer does not do op {op['op']!r}")


def _containers(doc: Doc) -> list[Doc]:
    spec = doc.get("spec", {}).get("template", {}).get("spec", {})
    return list(spec.get("containers", [])) + list(spec.get("initContainers", []))


def render_here(folder: Path) -> list[Doc]:
    """``kustomize build`` for resources, namespace, images and JSON 6902 patches."""
    k = yaml.safe_load((folder / "kustomization.yaml").read_text())
    extra = set(k) - {"apiVersion", "kind", "resources", "namespace", "images", "patches"}
    assert not extra, f"the test's renderer does not do {sorted(extra)}: extend it"
    docs: list[Doc] = []
    for res in k.get("resources", []):
        p = folder / res
        docs += render_here(p) if p.is_dir() else [d for d in yaml.safe_load_all(p.read_text()) if d]
    for patch in k.get("patches", []):
        ops = yaml.safe_load(patch["patch"] if "patch" in patch else (folder / patch["path"]).read_text())
        target = patch["target"]
        hits = [
            d
            for d in docs
            if all(d.get(f) == target[f] for f in ("kind",) if f in target)
            and ("name" not in target or d["metadata"]["name"] == target["name"])
        ]
        assert hits, f"patch target {target} matches nothing"
        for d in hits:
            _json_patch(d, ops)
    if "namespace" in k:
        for d in docs:
            if d["kind"] != "Namespace":
                d["metadata"]["namespace"] = k["namespace"]
    for img in k.get("images", []):
        for d in docs:
            for c in _containers(d):
                name = re.split(r"[:@]", c["image"], maxsplit=1)[0]
                if name == img["name"]:
                    tag = img.get("newTag") or (c["image"][len(name) + 1 :] if ":" in c["image"] else "")
                    c["image"] = img.get("newName", name) + (f":{tag}" if tag else "")
    return docs


def render_kubectl(folder: Path) -> list[Doc]:
    out = subprocess.run(
        ["kubectl", "kustomize", str(folder)], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    return [d for d in yaml.safe_load_all(out) if d]


def _by_key(docs: list[Doc]) -> dict[tuple[str, str], Doc]:
    out = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    assert len(out) == len(docs), "two objects of the same kind and name"
    return out


@pytest.fixture(scope="module", params=["base", "overlay"])
def rendered(request: pytest.FixtureRequest) -> tuple[str, dict[tuple[str, str], Doc]]:
    folder = BASE if request.param == "base" else OVERLAY
    here = _by_key(render_here(folder))
    if shutil.which("kubectl"):
        assert _by_key(render_kubectl(folder)) == here, "the test's renderer disagrees with kubectl"
    return request.param, here


# ---------------------------------------------------------------- the schemas


@pytest.mark.parametrize("version", VERSIONS)
def test_every_object_is_valid(rendered: tuple[str, dict[tuple[str, str], Doc]], version: str) -> None:
    _, docs = rendered
    assert {k for k, _ in docs} >= {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget"}
    for doc in docs.values():
        # strict: an unknown field (a typo) is an error, not silently dropped by the API server.
        kubernetes_validate.validate(doc, version, strict=True)


def test_an_invalid_object_is_refused() -> None:
    """The validation is real: a misspelt field and a wrong type are errors."""
    dep = _by_key(render_here(BASE))[("Deployment", "dmin-serve")]
    typo = copy.deepcopy(dep)
    typo["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"httpGet": {"path": "/ready"}}
    wrong = copy.deepcopy(dep)
    wrong["spec"]["replicas"] = "two"
    for bad in (typo, wrong):
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(bad, VERSIONS[-1], strict=True)


# ---------------------------------------------------------------- agreement with the service


def _deployment(docs: dict[tuple[str, str], Doc]) -> tuple[Doc, Doc, Doc]:
    dep = docs[("Deployment", "dmin-serve")]
    pod = dep["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    return dep, pod, container


def test_selectors_and_targets_agree(rendered: tuple[str, dict[tuple[str, str], Doc]]) -> None:
    _, docs = rendered
    dep, pod, c = _deployment(docs)
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    svc = docs[("Service", "dmin-serve")]
    assert svc["spec"]["selector"].items() <= labels.items()
    port_names = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert all(p["targetPort"] in port_names for p in svc["spec"]["ports"])
    pdb = docs[("PodDisruptionBudget", "dmin-serve")]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    hpa = docs[("HorizontalPodAutoscaler", "dmin-serve")]
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"], ref["apiVersion"]) == ("Deployment", "dmin-serve", dep["apiVersion"])
    assert hpa["spec"]["minReplicas"] >= 2 and pdb["spec"]["maxUnavailable"] == 1  # one always serves
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and metric["resource"]["target"]["type"] == "Utilization"
    assert "cpu" in c["resources"]["requests"], "CPU utilisation is relative to the request"
    env = {e["name"]: e.get("value") for e in c["env"]}
    assert int(env["DMIN_PORT"]) == port_names["http"] and env["DMIN_HOST"] == "0.0.0.0"


def test_probes_name_the_service_routes(rendered: tuple[str, dict[tuple[str, str], Doc]]) -> None:
    from dmin.service.app import create_app
    from dmin.service.settings import Settings

    _, docs = rendered
    _, _, c = _deployment(docs)
    assert c["readinessProbe"]["httpGet"]["path"] == "/ready"
    assert c["livenessProbe"]["httpGet"]["path"] == "/health"
    assert c["startupProbe"]["httpGet"]["path"] == "/health"
    from fastapi.testclient import TestClient

    # No lifespan (no model load): /health answers, /ready says "not yet", neither is a 404.
    client = TestClient(create_app(Settings(warmup=False)))
    assert client.get("/health").status_code == 200
    assert client.get("/ready").status_code == 503


def test_settings_and_token(rendered: tuple[str, dict[tuple[str, str], Doc]]) -> None:
    from dmin.service.settings import Settings

    _, docs = rendered
    _, _, c = _deployment(docs)
    prefix = str(Settings.model_config.get("env_prefix", ""))
    fields = {prefix + name.upper() for name in Settings.model_fields}
    env = {e["name"]: e for e in c["env"]}
    unknown = sorted(n for n in env if n.startswith(prefix) and n not in fields)
    assert not unknown, f"not service settings: {unknown}"
    token = env[prefix + "API_TOKEN"]
    assert "value" not in token, "the token must come from a Secret, not the manifest"
    ref = token["valueFrom"]["secretKeyRef"]
    assert ref["name"] and ref["key"] and not ref.get("optional", False)
    assert int(env[prefix + "WORKERS"]["value"]) == 1  # replicas are the unit of scale


def test_hardened_pod(rendered: tuple[str, dict[tuple[str, str], Doc]]) -> None:
    _, docs = rendered
    _, pod, c = _deployment(docs)
    uid = re.search(r"--uid (\d+)", (ROOT / "Dockerfile").read_text())
    assert uid, "the Dockerfile's user"
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] == int(uid.group(1))
    sc = c["securityContext"]
    assert sc["readOnlyRootFilesystem"] is True and sc["allowPrivilegeEscalation"] is False
    assert sc["capabilities"]["drop"] == ["ALL"]
    vols = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m["name"] for m in c["volumeMounts"]}
    assert "emptyDir" in vols[mounts["/tmp"]], "a writable /tmp on a read-only root"
    req, lim = c["resources"]["requests"], c["resources"]["limits"]
    assert set(req) == set(lim) == {"cpu", "memory"}


def _graceful_shutdown_s(monkeypatch: pytest.MonkeyPatch) -> float:
    """The drain ``dmin serve`` asks uvicorn for, read from the real command (uvicorn.run stubbed)."""
    import uvicorn
    from dmin.service import cli

    seen: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    old = signal.getsignal(signal.SIGTERM)
    try:
        assert cli._serve(argparse.Namespace(host=None, port=None, workers=None)) == 0
    finally:
        signal.signal(signal.SIGTERM, old)
    return float(seen["timeout_graceful_shutdown"])


def test_termination_covers_the_drain(
    rendered: tuple[str, dict[tuple[str, str], Doc]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """preStop (endpoints leave the Service first) + uvicorn's drain fit in the grace period."""
    _, docs = rendered
    _, pod, c = _deployment(docs)
    cmd = c["lifecycle"]["preStop"]["exec"]["command"]
    assert cmd[0] == "sleep"
    pre_stop = float(cmd[1])
    drain = _graceful_shutdown_s(monkeypatch)
    assert pre_stop >= 1
    assert pod["terminationGracePeriodSeconds"] > pre_stop + drain


def test_overlay_sets_namespace_and_image() -> None:
    docs = _by_key(render_here(OVERLAY))
    ns = yaml.safe_load((OVERLAY / "kustomization.yaml").read_text())["namespace"]
    assert ("Namespace", ns) in docs
    assert all(d["metadata"].get("namespace") == ns for (k, _), d in docs.items() if k != "Namespace")
    _, _, c = _deployment(docs)
    assert c["image"] == "registry.example.com/dmin-serve:0.1.0"
    base_hpa = _by_key(render_here(BASE))[("HorizontalPodAutoscaler", "dmin-serve")]
    assert (
        docs[("HorizontalPodAutoscaler", "dmin-serve")]["spec"]["maxReplicas"]
        > base_hpa["spec"]["maxReplicas"]
    )
