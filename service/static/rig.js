// The rig panel's content: what POST /rig said about a clip's rig, as plain strings and rows.
// No DOM here, so that node can run it against a real answer (tests/test_web.py).

function fmt(x, digits = 4) {
  return Number.isFinite(x) ? String(Number(x.toPrecision(digits))) : "\u2013";
}

// info: the /rig answer; name: the clip's file name.
export function rigSummary(info, name = "") {
  const joints = Object.entries(info.joints || {});
  const carried = info.carried || [];
  const missing = info.missing || [];
  const kind = info.kind === "native" ? "native (the model's own skeleton)" : "retargeted";
  const title = `${name ? `${name}: ` : ""}${joints.length} joints mapped, ${kind}`;
  const facts = [
    ["up axis", info.up ?? "\u2013"],
    ["scale", info.scale == null ? "\u2013" : `\u00d7${fmt(info.scale)}`],
    ["frame rate", `${fmt(info.fps)} fps` + (info.model_fps && Math.abs(info.fps - info.model_fps) > 1e-3 * info.model_fps
      ? ` (resampled to ${fmt(info.model_fps)})` : "")],
    ["frames", String(info.frames ?? "\u2013")],
  ];
  return {
    title,
    ok: info.supported !== false,
    warning: info.supported === false ? `DMIN cannot run on this clip: ${info.reason || "unsupported"}` : "",
    facts,
    // Clip joint -> model joint, the clip's names as they come.
    rows: joints.map(([clip, model]) => [clip, model]),
    carried: carried.length ? `Carried through (interpolated between the keys): ${carried.join(", ")}` : "No joints carried.",
    missing: missing.length ? `Model joints the clip lacks (neutral pose): ${missing.join(", ")}` : "Every model joint found.",
  };
}

// An error of POST /rig (not a humanoid, a bad joint map...) in the panel's terms.
export function rigFailure(message, name = "") {
  return { title: `${name ? `${name}: ` : ""}no mapping`, ok: false, warning: message, facts: [], rows: [],
    carried: "", missing: "" };
}
