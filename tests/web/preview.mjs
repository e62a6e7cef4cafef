// The preview page, end to end in headless Chromium (Debian's /usr/bin/chromium, driven by
// playwright-core: no browser download). Run by tests/test_web.py:
//
//   node tests/web/preview.mjs --url http://127.0.0.1:PORT --before a.bvh --after b.bvh --out DIR
//       [--frames 30] [--chromium /usr/bin/chromium] [--token T]
//
// Uploads the pair, interpolates, scrubs to frames in the before clip and in the transition,
// reads the canvas pixels back, shows the Interp result beside, downloads the BVH and takes
// screenshots; then adds keys from both clips, interpolates through them and reads the answer
// and the timeline marks, and makes the service refuse them (422s shown). Prints one JSON object with what it measured; tests/test_web.py checks it.

import { parseArgs } from "node:util";
import { writeFileSync } from "node:fs";
import path from "node:path";
import { chromium } from "playwright-core";

const { values: args } = parseArgs({
  options: {
    url: { type: "string" },
    before: { type: "string" },
    after: { type: "string" },
    out: { type: "string" },
    frames: { type: "string", default: "30" },
    chromium: { type: "string", default: "/usr/bin/chromium" },
    token: { type: "string", default: "" },
  },
});

// Pixel census of the WebGL canvas (preserveDrawingBuffer keeps it readable): how many pixels
// have the transition's colours, and a coarse fingerprint to compare frames.
async function census(page) {
  return page.evaluate(() => {
    const src = document.getElementById("canvas");
    const c = document.createElement("canvas");
    c.width = src.width;
    c.height = src.height;
    const ctx = c.getContext("2d");
    ctx.drawImage(src, 0, 0);
    const d = ctx.getImageData(0, 0, c.width, c.height).data;
    let orange = 0;
    let green = 0;
    let lit = 0;
    const sample = [];
    for (let i = 0; i < d.length; i += 4) {
      if (d[i] + d[i + 1] + d[i + 2] > 150) lit++;
      // Lit or shaded, the transition stays orange-ish (r >> b) and the Interp green (g >> r, b).
      if (d[i] > 150 && d[i] - d[i + 2] > 90 && d[i + 1] > 50 && d[i + 1] < d[i] - 30) orange++;
      if (d[i + 1] > 110 && d[i + 1] - d[i] > 50 && d[i + 1] - d[i + 2] > 25) green++;
      if (i % (4 * 97) === 0) sample.push(d[i], d[i + 1], d[i + 2]);
    }
    return { width: c.width, height: c.height, orange, green, lit, sample };
  });
}

function changed(a, b) {
  let n = 0;
  for (let i = 0; i < a.sample.length; i++) if (Math.abs(a.sample[i] - b.sample[i]) > 8) n++;
  return n / a.sample.length;
}

async function scrubTo(page, frame) {
  await page.locator("#scrubber").fill(String(frame));
  await page.waitForFunction((f) => window.dminPreview.state.frame === f, frame);
}

const browser = await chromium.launch({
  executablePath: args.chromium,
  headless: true,
  // Root in a container: no sandbox. WebGL through SwiftShader (software), as there is no GPU.
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
});
const result = { errors: [] };
try {
  const context = await browser.newContext({ viewport: { width: 1280, height: 720 }, acceptDownloads: true });
  const page = await context.newPage();
  page.on("pageerror", (e) => result.errors.push(`pageerror: ${e.message}`));
  page.on("console", (m) => { if (m.type() === "error") result.errors.push(`console: ${m.text()}`); });
  page.on("requestfailed", (r) => result.errors.push(`requestfailed: ${r.url()}`));
  const t0 = Date.now();
  await page.goto(args.url + "/", { waitUntil: "load" });
  if (args.token) {
    // Without the token the page cannot read the model info: it opens the Service section.
    await page.waitForSelector("#service[open]");
    result.before_token = result.errors.splice(0); // the expected 401 of GET /model
    await page.fill("#token", args.token);
    await page.dispatchEvent("#token", "change");
  }
  await page.setInputFiles("#before-file", args.before);
  await page.setInputFiles("#after-file", args.after);
  await page.fill("#frames", args.frames);
  await page.click("#interpolate");
  await page.waitForSelector("#status.ok, #status.error", { timeout: 60000 });
  result.status = await page.textContent("#status");
  if (!(await page.$("#status.ok"))) throw new Error(`interpolation failed: ${result.status}`);
  result.interpolate_ms = Date.now() - t0;

  const info = await page.evaluate(() => {
    const { clip, resp } = window.dminPreview.state.dmin;
    return { numFrames: clip.numFrames, segments: clip.segments, frames: resp.frames, joints: clip.parents.length };
  });
  Object.assign(result, info);
  // It plays by itself: the frame advances.
  const f1 = await page.evaluate(() => window.dminPreview.state.frame);
  await page.waitForFunction((f) => window.dminPreview.state.frame !== f, f1, { timeout: 10000 });
  result.playing = true;
  await page.click("#play"); // pause
  result.paused = await page.evaluate(() => !window.dminPreview.state.playing);

  const [nb, nt] = info.segments;
  const frames = { before: Math.max(0, nb - 25), transition: nb + Math.floor(nt / 2), after: nb + nt + 5 };
  result.census = {};
  for (const [name, f] of Object.entries(frames)) {
    await scrubTo(page, f);
    result.census[name] = await census(page);
    result[`label_${name}`] = await page.textContent("#frame-label");
  }
  result.changed_before_transition = changed(result.census.before, result.census.transition);
  result.changed_transition_after = changed(result.census.transition, result.census.after);

  // Interp beside: a second skeleton whose transition frames are green.
  await page.check("#show-interp");
  await page.waitForFunction(() => window.dminPreview.state.interp !== null, null, { timeout: 60000 });
  await page.waitForSelector("#status.ok");
  await scrubTo(page, frames.transition);
  result.census.interp = await census(page);
  result.interp_frames = await page.evaluate(() => window.dminPreview.state.interp.resp.frames);
  result.interp_method = await page.evaluate(() => window.dminPreview.state.interp.resp.method);

  await page.screenshot({ path: path.join(args.out, "web-preview.png") });

  const [download] = await Promise.all([page.waitForEvent("download"), page.click("#download")]);
  result.download_name = download.suggestedFilename();
  result.download_path = path.join(args.out, "download.bvh");
  await download.saveAs(result.download_path);
  // The bundled pair (GET /examples/*, with the token) and a gap chosen by the AIN.
  await page.uncheck("#show-interp");
  await page.click("#use-examples");
  await page.waitForFunction(() => document.getElementById("clip-names").textContent.startsWith("walk.bvh"));
  result.example_names = await page.textContent("#clip-names");
  await page.check("#auto");
  result.frames_disabled_with_auto = await page.isDisabled("#frames");
  await page.click("#interpolate");
  await page.waitForSelector("#status.ok, #status.error", { timeout: 60000 });
  result.auto_status = await page.textContent("#status");
  result.auto = await page.evaluate(() => {
    const { clip, resp } = window.dminPreview.state.dmin;
    return { source: resp.frames_source, frames: resp.frames, segments: clip.segments, numFrames: clip.numFrames };
  });

  // Keys: frame 20 of the before clip at transition frame 10, frame 5 of the after clip at 22.
  await page.uncheck("#auto");
  await page.fill("#frames", "30");
  const addKey = async (source, clipFrame, at) => {
    await page.fill("#key-clip-frame", String(clipFrame));
    await page.selectOption("#key-source", source);
    await page.fill("#key-at", String(at));
    await page.click("#key-add");
  };
  await addKey("after", 5, 22);
  await addKey("before", 20, 10);
  await addKey("before", 99, 12); // the walk has 41 frames: refused on the page
  result.key_refused = await page.textContent("#status");
  result.key_list = await page.$$eval("#key-list li span", (els) => els.map((e) => e.textContent));
  const interpolate = async () => {
    await page.click("#interpolate");
    await page.waitForSelector("#status.ok, #status.error", { timeout: 60000 });
    return page.textContent("#status");
  };
  result.keys_status = await interpolate();
  result.keys_sent = await page.evaluate(() => window.dminPreview.state.dmin.keys);
  result.key_marks = await page.$$eval("#key-marks i", (els) => els.map((e) => e.style.left));
  const nbKeys = await page.evaluate(() => window.dminPreview.state.dmin.clip.segments[0]);
  await scrubTo(page, nbKeys + 10 - 1);
  result.label_key = await page.textContent("#frame-label");
  await scrubTo(page, nbKeys + 11 - 1);
  result.label_after_key = await page.textContent("#frame-label");
  await page.screenshot({ path: path.join(args.out, "web-keys.png") });
  result.keys_bvh_path = path.join(args.out, "keys.bvh");
  writeFileSync(result.keys_bvh_path, await page.evaluate(() => window.dminPreview.state.dmin.resp.bvh));
  // The service's 422s, shown: keys outside a shorter gap (the key named is marked), auto.
  const seen = result.errors.length;
  await page.fill("#frames", "8");
  result.keys_outside = await interpolate();
  result.keys_marked = await page.$$eval("#key-list li.error span", (els) => els.map((e) => e.textContent));
  await page.check("#auto");
  result.keys_auto = await interpolate();
  result.keys_refusals = result.errors.splice(seen); // the browser logs each refused request
  await page.click("#key-clear");
  result.keys_cleared = await page.$$eval("#key-list li", (els) => els.length);
  for (const c of Object.values(result.census)) delete c.sample;
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(result) + "\n");
