// Calibration page: the frame with its ground grid, horizon, ROI and markers; ROI editing
// by clicking corners; marker entry and fitting; self-calibration where the server has it.
"use strict";

const cameraId = Mohe.queryParam("id") || "";
const enc = encodeURIComponent(cameraId);
const view = document.getElementById("view");
let geometry = null;
let frame = null; // an ImageBitmap of the frame drawn under the overlay, or null
let mode = "view";
let roiDraft = [];
let markers = []; // {u, v, x, z, residuals}
let lastFit = null;
const LABEL_GAP_PX = 18; // the least room on screen between two distance labels, CSS px

function message(text, isError = false) {
  const node = document.getElementById("message");
  node.textContent = text;
  node.className = `message ${isError ? "error-text" : "muted"}`;
}

function polyline(ctx, points, close = false) {
  if (!points || points.length < 2) return;
  ctx.beginPath();
  points.forEach(([u, v], i) => (i ? ctx.lineTo(u, v) : ctx.moveTo(u, v)));
  if (close) ctx.closePath();
  ctx.stroke();
}

/** Do two labels' [left, right, baseline] (CSS px) come within LABEL_GAP_PX of each other? */
function labelsClash(a, b) {
  const apart = Math.max(a[0], b[0]) - Math.min(a[1], b[1]); // > 0: a clear gap side by side
  return Math.abs(a[2] - b[2]) < LABEL_GAP_PX && apart < LABEL_GAP_PX;
}

function draw() {
  if (!geometry) return;
  const [w, h] = geometry.image_size;
  view.width = w;
  view.height = h;
  const ctx = view.getContext("2d");
  const px = Math.max(1, w / 900); // line widths that read the same on any frame size
  if (frame) ctx.drawImage(frame, 0, 0, w, h);
  else { ctx.fillStyle = "#111"; ctx.fillRect(0, 0, w, h); }
  ctx.lineWidth = px;
  ctx.strokeStyle = "rgba(79,209,197,.8)";
  for (const line of geometry.grid) for (const seg of line.segments) polyline(ctx, seg);
  ctx.font = `${Math.round(12 * px)}px system-ui, sans-serif`;
  // Distance labels every 5 grid steps, where each z line is nearest the frame's centre,
  // nearest line first; towards the horizon the lines crowd together, so a label whose
  // text would come within LABEL_GAP_PX on screen of one already drawn is left out.
  const toScreen = view.clientWidth ? view.clientWidth / w : 1;
  const placed = []; // [left, right, baseline] of each label drawn, CSS px
  const labelled = geometry.grid
    .filter((line) => line.axis === "z" && line.value_m % (5 * geometry.grid_step_m) === 0)
    .filter((line) => line.segments.flat().length)
    .sort((a, b) => a.value_m - b.value_m);
  for (const line of labelled) {
    const points = line.segments.flat();
    const [u, v] = points.reduce((a, b) => (Math.abs(b[0] - w / 2) < Math.abs(a[0] - w / 2) ? b : a));
    const text = `z ${line.value_m} m`;
    const x = u + 4 * px;
    const y = v - 3 * px;
    const width = ctx.measureText(text).width;
    const box = [x * toScreen, (x + width) * toScreen, y * toScreen];
    if (placed.some((b) => labelsClash(b, box))) continue;
    placed.push(box);
    ctx.fillStyle = "rgba(0,0,0,.55)"; // a dark backing: legible on any frame
    ctx.fillRect(x - 2 * px, y - 12 * px, width + 4 * px, 15 * px);
    ctx.fillStyle = "rgba(79,209,197,.95)";
    ctx.fillText(text, x, y);
  }
  ctx.strokeStyle = "#f56565";
  ctx.lineWidth = 2 * px;
  ctx.setLineDash([10 * px, 6 * px]);
  polyline(ctx, geometry.horizon_px);
  ctx.setLineDash([]);
  ctx.strokeStyle = "#f6ad55";
  ctx.lineWidth = 3 * px;
  if (mode === "roi") {
    polyline(ctx, roiDraft, roiDraft.length >= 3);
    ctx.fillStyle = "#f6ad55";
    for (const [u, v] of roiDraft) ctx.fillRect(u - 4 * px, v - 4 * px, 8 * px, 8 * px);
  } else if (geometry.roi_px) {
    polyline(ctx, geometry.roi_px, true);
  }
  const shown = mode === "markers" ? markers : geometry.markers;
  ctx.strokeStyle = "#ecc94b";
  ctx.fillStyle = "#ecc94b";
  ctx.lineWidth = 2 * px;
  shown.forEach((m, i) => {
    ctx.beginPath();
    ctx.arc(m.u, m.v, 6 * px, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.fillText(String(i), m.u + 8 * px, m.v - 8 * px);
    const r = m.reprojected_px;
    if (r) {
      ctx.beginPath();
      ctx.moveTo(r[0] - 6 * px, r[1]); ctx.lineTo(r[0] + 6 * px, r[1]);
      ctx.moveTo(r[0], r[1] - 6 * px); ctx.lineTo(r[0], r[1] + 6 * px);
      ctx.stroke();
    }
  });
}

function summarise() {
  const g = geometry;
  const rows = [
    ["image", `${g.image_size[0]} × ${g.image_size[1]} px`],
    ["ground", g.ground],
    ["method", g.default_method],
    ["camera height", g.pose ? `${Mohe.fmt(g.pose.height_m, 3)} m` : "– (free homography)"],
    ["pitch / roll", g.pose ? `${Mohe.fmt(g.pose.pitch_deg, 2)}° / ${Mohe.fmt(g.pose.roll_deg, 2)}°` : "–"],
    ["ROI", g.roi ? `${g.roi.length} corners` : "whole frame"],
    ["markers", String(g.markers.length)],
  ];
  document.querySelector("#summary tbody").replaceChildren(...rows.map(([k, v]) =>
    Mohe.el("tr", {}, Mohe.el("th", { text: k }), Mohe.el("td", { text: v }))));
  document.getElementById("step").textContent = String(g.grid_step_m);
}

async function loadGeometry() {
  geometry = await Mohe.apiJson(`/cameras/${enc}/geometry`);
  summarise();
  draw();
}

async function loadFrame() {
  const camera = await Mohe.apiJson(`/cameras/${enc}`);
  document.getElementById("status").textContent = `${camera.status} · ${camera.frames_processed} frames`;
  if (!camera.frames_processed) {
    message("No frame measured yet on this camera: the overlay is drawn on black. " +
            "Choose a frame file above, or send one to /estimate.");
    return;
  }
  const blob = await (await Mohe.api(`/cameras/${enc}/frame.jpg?annotated=false`)).blob();
  frame = await createImageBitmap(blob);
}

function setMode(next) {
  mode = next;
  for (const name of ["view", "roi", "markers"]) {
    document.getElementById(`mode-${name}`).setAttribute("aria-pressed", String(name === mode));
  }
  document.getElementById("roi-panel").hidden = mode !== "roi";
  document.getElementById("markers-panel").hidden = mode !== "markers";
  if (mode === "roi") roiDraft = [];
  if (mode === "markers" && !markers.length) {
    markers = geometry.markers.map((m) => ({ u: m.u, v: m.v, x: m.x, z: m.z }));
    showMarkers();
  }
  draw();
}

function imagePoint(event) {
  const rect = view.getBoundingClientRect();
  return [
    Math.round(((event.clientX - rect.left) / rect.width) * view.width * 10) / 10,
    Math.round(((event.clientY - rect.top) / rect.height) * view.height * 10) / 10,
  ];
}

function onClick(event) {
  if (!geometry) return;
  const [u, v] = imagePoint(event);
  if (mode === "roi") {
    roiDraft.push([u, v]);
    document.getElementById("roi-count").textContent = String(roiDraft.length);
  } else if (mode === "markers") {
    markers.push({ u, v, x: null, z: null });
    lastFit = null;
    showMarkers();
    const inputs = document.querySelectorAll("#markers tbody input");
    if (inputs.length >= 2) inputs[inputs.length - 2].focus();
  }
  draw();
}

async function saveRoi(points) {
  try {
    geometry = await Mohe.sendJson("PUT", `/cameras/${enc}/roi`, { roi: points, space: "image" });
    message(points ? `ROI saved (${points.length} corners) into the profile.` : "ROI removed: the whole frame is measured.");
    summarise();
    setMode("view");
  } catch (error) {
    message(`ROI refused: ${error.message}`, true);
  }
}

function numberInput(m, key) {
  const input = Mohe.el("input", { type: "number", step: "0.01", "data-key": key });
  if (m[key] !== null && m[key] !== undefined) input.value = String(m[key]);
  input.addEventListener("input", () => {
    m[key] = input.value === "" ? null : Number(input.value);
    lastFit = null;
    document.getElementById("markers-save").disabled = true;
  });
  return input;
}

function showMarkers() {
  const fitted = lastFit ? lastFit.markers : [];
  const rows = markers.map((m, i) => {
    const f = fitted[i];
    const remove = Mohe.el("button", { title: "remove", text: "×" });
    remove.addEventListener("click", () => { markers.splice(i, 1); lastFit = null; showMarkers(); draw(); });
    return Mohe.el("tr", {},
      Mohe.el("td", { text: String(i) }),
      Mohe.el("td", { class: "num", text: Mohe.fmt(m.u, 1) }),
      Mohe.el("td", { class: "num", text: Mohe.fmt(m.v, 1) }),
      Mohe.el("td", {}, numberInput(m, "x")),
      Mohe.el("td", {}, numberInput(m, "z")),
      Mohe.el("td", { class: `num ${f && !f.homography_inlier ? "error-text" : ""}`,
        text: f ? `${Mohe.fmt(f.homography_residual_m, 3)} m` : "" }),
      Mohe.el("td", { class: `num ${f && !f.pose_inlier ? "error-text" : ""}`,
        text: f ? `${Mohe.fmt(f.pose_residual_px, 1)} px` : "" }),
      Mohe.el("td", {}, remove));
  });
  document.querySelector("#markers tbody").replaceChildren(...rows);
}

async function fitMarkers(save) {
  const report = document.getElementById("fit-report");
  const missing = markers.findIndex((m) => m.x === null || m.z === null);
  if (missing >= 0) {
    report.textContent = `Marker ${missing} has no ground position yet: type its x and z.`;
    report.className = "error-text";
    return;
  }
  try {
    lastFit = await Mohe.sendJson("POST", `/cameras/${enc}/markers`, { markers, save });
  } catch (error) {
    lastFit = null;
    report.textContent = `Refused: ${error.message}`;
    report.className = "error-text";
    document.getElementById("markers-save").disabled = true;
    showMarkers();
    return;
  }
  const p = lastFit.pose;
  const rms = lastFit.rms;
  report.className = "muted";
  report.textContent = `Camera ${Mohe.fmt(p.height_m, 3)} m above the ground, pitch ${Mohe.fmt(p.pitch_deg, 2)}°, ` +
    `roll ${Mohe.fmt(p.roll_deg, 2)}°. RMS: homography ${rms.homography ? Mohe.fmt(rms.homography.m, 3) : "–"} m, ` +
    `pose ${rms.pose ? Mohe.fmt(rms.pose.px, 2) : "–"} px.` + (lastFit.saved ? " Saved into the profile." : "");
  document.getElementById("markers-save").disabled = lastFit.saved;
  showMarkers();
  if (lastFit.saved) await loadGeometry();
}

let selfcalTimer = null;

/** A progress or commit answer as rows: scalars, and one level into objects (fit, …). */
function showProgress(status) {
  const rows = [];
  const row = (k, v) => rows.push(Mohe.el("tr", {}, Mohe.el("th", { text: k }),
    Mohe.el("td", { text: v === null ? "–" : String(v) })));
  for (const [key, value] of Object.entries(status)) {
    if (key === "lens") continue; // its own table (showLens)
    if (value !== null && typeof value === "object" && !Array.isArray(value)) {
      for (const [sub, v] of Object.entries(value)) if (typeof v !== "object") row(`${key} ${sub}`, v);
    } else if (!Array.isArray(value)) {
      row(key, value);
    }
  }
  document.querySelector("#selfcal-progress tbody").replaceChildren(...rows);
}

/** "value ± σ unit", or "value unit" without a σ. */
function withSigma(value, sigma, digits, unit, signed = false) {
  if (value === null || value === undefined) return "–";
  const v = signed && value >= 0 ? `+${Mohe.fmt(value, digits)}` : Mohe.fmt(value, digits);
  return sigma === null || sigma === undefined ? `${v}${unit}` : `${v} ± ${Mohe.fmt(sigma, digits)}${unit}`;
}

/** The fitted (or given) lens of a fit: focal length, field of view and k1, each ± σ. */
function showLens(lens) {
  const body = document.querySelector("#selfcal-lens tbody");
  if (!lens) { body.replaceChildren(); return; }
  const source = !lens.focal_fitted ? " (the profile's)"
    : lens.focal_from_prior ? " (fitted, mostly from the lens prior)" : " (fitted)";
  const rows = [
    ["focal length", withSigma(lens.focal_px, lens.focal_sigma_px, 0, " px") + source],
    ["field of view", `${withSigma(lens.hfov_deg, lens.hfov_sigma_deg, 1, "°")} horizontal`],
    ["lens k1", lens.k1 === null ? "the profile's lens"
      : `${withSigma(lens.k1, lens.k1_sigma, 3, "", true)} (fitted)`],
  ];
  body.replaceChildren(...rows.map(([k, v]) =>
    Mohe.el("tr", {}, Mohe.el("th", { text: k }), Mohe.el("td", { text: v }))));
}

async function pollSelfCalibration() {
  try {
    const status = await Mohe.apiJson(`/cameras/${enc}/calibration`);
    showProgress(status);
    showLens(status.fit ? status.fit.lens : null);
    selfcalTimer = setTimeout(pollSelfCalibration, 2000);
  } catch (error) {
    document.getElementById("selfcal").textContent = `Stopped: ${error.message}`;
    selfcalTimer = null;
    selfcalRunning(false);
  }
}

const RUNNING_KEY = `mohe.calibrating.${cameraId}`;

function selfcalRunning(running) {
  if (running) sessionStorage.setItem(RUNNING_KEY, "1");
  else sessionStorage.removeItem(RUNNING_KEY);
  document.getElementById("selfcal-start").hidden = running;
  document.getElementById("selfcal-commit").hidden = !running;
  document.getElementById("selfcal-cancel").hidden = !running;
  if (!running && selfcalTimer) { clearTimeout(selfcalTimer); selfcalTimer = null; }
}

async function probeSelfCalibration() {
  // The API is optional: look for it in the OpenAPI document (public) rather than asking
  // for a session that may not exist.
  const text = document.getElementById("selfcal");
  const doc = await (await fetch("/openapi.json")).json();
  if (!doc.paths["/cameras/{camera_id}/calibration"]) {
    text.textContent = "This server has no self-calibration API yet (POST /cameras/{id}/calibration).";
    return;
  }
  text.textContent = "Collect people walking through the scene from the frames this camera " +
    "measures, then commit the fitted mount. Height of a reference walker (optional):";
  document.getElementById("selfcal-controls").hidden = false;
  document.getElementById("selfcal-start").onclick = async () => {
    const height = document.getElementById("selfcal-height").value;
    const options = height ? { height_m: Number(height) } : {};
    if (document.getElementById("selfcal-focal").checked) options.fit_focal = true;
    try {
      const status = await Mohe.sendJson("POST", `/cameras/${enc}/calibration`, options);
      showProgress(status);
      showLens(status.fit ? status.fit.lens : null);
      selfcalRunning(true);
      selfcalTimer = setTimeout(pollSelfCalibration, 2000);
    } catch (error) {
      message(`Self-calibration refused: ${error.message}`, true);
    }
  };
  document.getElementById("selfcal-commit").onclick = async () => {
    try {
      const done = await Mohe.sendJson("POST", `/cameras/${enc}/calibration/commit`, {});
      showProgress(done);
      showLens(done.lens);
      selfcalRunning(false);
      message("Self-calibration committed into the profile.");
      await loadGeometry();
    } catch (error) {
      message(`Commit refused: ${error.message}`, true);
    }
  };
  document.getElementById("selfcal-cancel").onclick = async () => {
    await Mohe.api(`/cameras/${enc}/calibration`, { method: "DELETE" }).catch(() => null);
    selfcalRunning(false);
    showLens(null);
  };
  // A session this tab started before a reload: follow it again.
  if (sessionStorage.getItem(RUNNING_KEY)) {
    selfcalRunning(true);
    pollSelfCalibration();
  }
}

function wire() {
  document.getElementById("title").textContent = `Calibration of ${cameraId}`;
  document.getElementById("camera-link").href = `/ui/camera.html?id=${enc}`;
  view.addEventListener("click", onClick);
  document.getElementById("mode-view").addEventListener("click", () => setMode("view"));
  document.getElementById("mode-roi").addEventListener("click", () => setMode("roi"));
  document.getElementById("mode-markers").addEventListener("click", () => setMode("markers"));
  document.getElementById("roi-save").addEventListener("click", () => {
    if (roiDraft.length < 3) message("An ROI needs at least 3 corners.", true);
    else saveRoi(roiDraft);
  });
  document.getElementById("roi-undo").addEventListener("click", () => {
    roiDraft.pop();
    document.getElementById("roi-count").textContent = String(roiDraft.length);
    draw();
  });
  document.getElementById("roi-clear").addEventListener("click", () => saveRoi(null));
  document.getElementById("markers-fit").addEventListener("click", () => fitMarkers(false));
  document.getElementById("markers-save").addEventListener("click", () => fitMarkers(true));
  document.getElementById("frame-file").addEventListener("change", async (e) => {
    if (!e.target.files.length) return;
    frame = await createImageBitmap(e.target.files[0]);
    draw();
  });
}

wire();
window.addEventListener("resize", draw); // label spacing is measured on screen
Mohe.ready()
  .then(() => Promise.all([loadGeometry(), loadFrame()]))
  .then(draw)
  .then(probeSelfCalibration)
  .catch((error) => message(error.message, true));
