// Camera page: live annotated view, current objects, per-class height histograms, settled
// track heights over time, and measuring a dropped image or video over /stream.
"use strict";

const cameraId = Mohe.queryParam("id") || "";
const enc = encodeURIComponent(cameraId);
const POLL_MS = 700;
const SPAN_S = 120;
const MAX_TRACKS = 8;
const heightsByClass = new Map(); // label -> [height m]
const trackSeries = new Map(); // "label #id" -> [[t s, height m]]
let lastFrames = -1;
let showingFile = null; // the name of the dropped file on view, null for the live view

/** Short words for a reason in the folded count ("4 implausible, 1 too small, 1 held"). */
const SHORT_REASONS = Object.freeze({
  implausible_height: "implausible",
  box_too_small: "too small",
  held: "held",
  duplicate: "duplicate",
  outside_roi: "outside the ROI",
});

function measured(o) {
  return o.height_m !== null && o.height_m !== undefined;
}

/** "6 not measured: 4 implausible, 1 too small, 1 held" (most frequent reason first). */
function notMeasuredText(rejected) {
  const counts = new Map();
  for (const o of rejected) {
    const word = SHORT_REASONS[o.reason] || Mohe.reasonText(o.reason);
    counts.set(word, (counts.get(word) || 0) + 1);
  }
  const parts = [...counts].sort((a, b) => b[1] - a[1]).map(([word, n]) => `${n} ${word}`);
  return `${rejected.length} not measured: ${parts.join(", ")}`;
}

function objectRow(o) {
  const label = o.detector_label ? `${o.label} (detector: ${o.detector_label})` : o.label;
  return Mohe.el("tr", { class: measured(o) ? "measured" : "not-measured" },
    Mohe.el("td", { text: label }),
    Mohe.el("td", { class: "num", text: Mohe.heightText(o) }),
    Mohe.el("td", { class: "num", text: o.distance_m === null ? "–" : `${Mohe.fmt(o.distance_m, 1)} m` }),
    Mohe.el("td", { class: "num", text: o.track_id === null || o.track_id === undefined ? "–" : `#${o.track_id}` }),
    Mohe.el("td", { class: "num", text: o.track_height_m ? `${Mohe.fmt(o.track_height_m)} m` : "–" }));
}

let rejectedOpen = false; // the operator's choice survives the next frame

/** Measured objects first; the ones without a height folded under one count row. */
function showTable(objects) {
  const rows = objects.filter(measured).map(objectRow);
  const rejected = objects.filter((o) => !measured(o));
  if (rejected.length) {
    const toggle = Mohe.el("button", { type: "button", class: "fold", text: notMeasuredText(rejected) });
    toggle.setAttribute("aria-expanded", String(rejectedOpen));
    const folded = rejected.map(objectRow);
    for (const row of folded) row.hidden = !rejectedOpen;
    toggle.addEventListener("click", () => {
      rejectedOpen = !rejectedOpen;
      toggle.setAttribute("aria-expanded", String(rejectedOpen));
      for (const row of folded) row.hidden = !rejectedOpen;
    });
    rows.push(Mohe.el("tr", { class: "not-measured-count" }, Mohe.el("td", { colspan: "5" }, toggle)), ...folded);
  }
  if (!rows.length) rows.push(Mohe.el("tr", {}, Mohe.el("td", { colspan: "5", class: "muted", text: "no objects" })));
  document.querySelector("#objects tbody").replaceChildren(...rows);
}

function histogramFor(label) {
  let canvas = document.querySelector(`canvas[data-class="${CSS.escape(label)}"]`);
  if (!canvas) {
    const box = document.getElementById("histograms");
    const k = box.children.length;
    const title = Mohe.el("div", { class: "muted" });
    canvas = Mohe.el("canvas", { class: "chart", "data-class": label });
    canvas.dataset.colour = Charts.PALETTE[k % Charts.PALETTE.length];
    box.append(Mohe.el("figure", { class: "histogram" }, title, canvas));
  }
  return canvas;
}

/** Fold one result into the table, the histograms and the track series. */
function take(result) {
  showTable(result.objects);
  const now = performance.now() / 1000;
  for (const o of result.objects) {
    if (o.height_m === null || o.height_m === undefined) continue;
    if (!heightsByClass.has(o.label)) heightsByClass.set(o.label, []);
    heightsByClass.get(o.label).push(o.height_m);
    if (o.track_id !== null && o.track_id !== undefined && o.track_height_m) {
      const name = `${o.label} #${o.track_id}`;
      if (!trackSeries.has(name)) trackSeries.set(name, []);
      trackSeries.get(name).push([now, o.track_height_m]);
    }
  }
  for (const [name, points] of trackSeries) {
    while (points.length && now - points[0][0] > SPAN_S) points.shift();
    if (!points.length) trackSeries.delete(name);
  }
  while (trackSeries.size > MAX_TRACKS) trackSeries.delete(trackSeries.keys().next().value);
  drawCharts();
}

function drawCharts() {
  for (const [label, values] of heightsByClass) {
    const canvas = histogramFor(label);
    const hi = Math.max(2.5, Math.ceil(Math.max(...values) * 2) / 2);
    canvas.previousSibling.textContent = `${label}: ${values.length} measured, median ${
      Mohe.fmt([...values].sort((a, b) => a - b)[Math.floor(values.length / 2)])} m`;
    Charts.drawHistogram(canvas, values, { hi, colour: canvas.dataset.colour });
  }
  Charts.drawSeries(document.getElementById("tracks"), trackSeries, { spanS: SPAN_S });
  const legend = [...trackSeries.keys()].map((name, k) => {
    const swatch = Mohe.el("i");
    swatch.style.background = Charts.PALETTE[k % Charts.PALETTE.length]; // CSSOM: allowed by the CSP
    return Mohe.el("span", {}, swatch, name);
  });
  document.getElementById("tracks-legend").replaceChildren(...legend);
}

/** The live view: the newest frame, or "no frame yet" until there is one. */
function showLive() {
  const img = document.getElementById("live");
  const hasFrame = Boolean(img.dataset.frames);
  img.hidden = !hasFrame;
  document.getElementById("live-empty").hidden = hasFrame;
  document.getElementById("dropped-view").hidden = true;
  document.getElementById("back-to-live").hidden = true;
}

/** The camera's pulled source, its state and, when it fails, why and when it is retried. */
function showSource(camera, problem) {
  const line = document.getElementById("source");
  const source = camera.source;
  line.className = `source-line ${problem ? problem.level : "muted"}`;
  if (camera.status === "error") {
    line.textContent = "Source: none running, the camera's profile does not load (why: below).";
  } else if (!source) {
    line.textContent = "Source: none (no pulled source; frames come from /estimate and /stream clients).";
  } else if (problem) {
    line.textContent = `Source ${source.url} · ${problem.text}`;
  } else {
    const extra = source.state === "live"
      ? ` · ${source.frames_read} frames read, ${source.frames_measured} measured`
      : source.reason ? ` (${source.reason})` : "";
    line.textContent = `Source ${source.url} · ${source.state}${extra}`;
  }
}

async function poll() {
  const message = document.getElementById("message");
  try {
    const camera = await Mohe.apiJson(`/cameras/${enc}`);
    const problem = Mohe.cameraProblem(camera);
    document.getElementById("status").textContent =
      `${problem ? problem.badge : camera.status} · ${Mohe.fmt(camera.fps_recent, 1)} fps · ` +
      `${camera.frames_dropped} dropped`;
    showSource(camera, problem);
    if (camera.status === "error") message.textContent = `Profile error: ${camera.error}`;
    if (camera.status === "ready" && camera.frames_processed && camera.frames_processed !== lastFrames) {
      lastFrames = camera.frames_processed;
      const img = document.getElementById("live");
      await Mohe.showJpeg(img, `/cameras/${enc}/frame.jpg?annotated=true&width=1280`);
      img.dataset.frames = String(lastFrames);
      if (!showingFile) {
        showLive();
        document.getElementById("live-info").textContent = `frame ${lastFrames}`;
        take(await Mohe.apiJson(`/cameras/${enc}/latest`));
      }
    }
  } catch (error) {
    message.textContent = error.message;
  }
  setTimeout(poll, POLL_MS);
}

/** Send one encoded frame over the socket and wait for its result. */
function measure(socket, bytes) {
  return new Promise((resolve, reject) => {
    socket.addEventListener("message", (e) => resolve(JSON.parse(e.data)), { once: true });
    socket.addEventListener("close", (e) => reject(new Error(e.reason || "stream closed")), { once: true });
    socket.send(bytes);
  });
}

function showMeasured(source, width, height, result) {
  const canvas = document.getElementById("dropped-view");
  canvas.hidden = false;
  document.getElementById("live").hidden = true;
  document.getElementById("live-empty").hidden = true;
  document.getElementById("back-to-live").hidden = false;
  canvas.width = width;
  canvas.height = height;
  const ctx = canvas.getContext("2d");
  ctx.drawImage(source, 0, 0, width, height);
  if (result.error) {
    document.getElementById("message").textContent = `${result.error.error}: ${result.error.detail}`;
    return;
  }
  Mohe.drawObjects(ctx, result.objects, 1);
  take(result);
}

/** Why the browser could not read a file as a picture, in words. */
function unreadable(file, kind) {
  const type = file.type ? ` (${file.type})` : "";
  return new Error(`this browser cannot read it as ${kind}${type}: drop a JPEG or PNG image, or a video`);
}

async function measureFile(file) {
  const message = document.getElementById("message");
  message.textContent = "";
  showingFile = file.name;
  document.getElementById("live-info").textContent = `${file.name}: measuring…`;
  let socket = null;
  let measured = false;
  try {
    if (file.type.startsWith("video/")) {
      socket = await Mohe.openSocket(`/stream?camera=${enc}`);
      await measureVideo(socket, file);
      measured = true;
    } else {
      const bitmap = await createImageBitmap(file).catch(() => { throw unreadable(file, "an image"); });
      socket = await Mohe.openSocket(`/stream?camera=${enc}`);
      const result = await measure(socket, await file.arrayBuffer());
      showMeasured(bitmap, bitmap.width, bitmap.height, result);
      document.getElementById("live-info").textContent = file.name;
      measured = true;
    }
  } catch (error) {
    message.textContent = `Could not measure ${file.name}: ${error.message}`;
  } finally {
    if (socket) socket.close();
    if (!measured) backToLive();
  }
}

async function measureVideo(socket, file) {
  const video = document.getElementById("video");
  const url = URL.createObjectURL(file);
  video.src = url;
  try {
    await video.play();
  } catch (_) {
    URL.revokeObjectURL(url);
    throw unreadable(file, "a video");
  }
  video.pause();
  const grab = document.createElement("canvas");
  grab.width = video.videoWidth;
  grab.height = video.videoHeight;
  const step = 0.2; // seconds of video between measured frames
  let n = 0;
  for (let k = 0; k * step < video.duration; k += 1) {
    const t = k * step;
    video.currentTime = t;
    await new Promise((resolve) => video.addEventListener("seeked", resolve, { once: true }));
    grab.getContext("2d").drawImage(video, 0, 0);
    const blob = await new Promise((resolve) => grab.toBlob(resolve, "image/jpeg", 0.9));
    const result = await measure(socket, await blob.arrayBuffer());
    showMeasured(grab, grab.width, grab.height, result);
    n += 1;
    document.getElementById("live-info").textContent = `${file.name}: frame ${n} at ${t.toFixed(1)} s`;
  }
  URL.revokeObjectURL(url);
}

function backToLive() {
  showingFile = null;
  lastFrames = -1; // redraw the newest frame at the next poll
  const img = document.getElementById("live");
  document.getElementById("live-info").textContent = img.dataset.frames ? `frame ${img.dataset.frames}` : "";
  showLive();
}

function setUpDrop() {
  document.getElementById("back-to-live").addEventListener("click", backToLive);
  const zone = document.getElementById("drop");
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    if (e.dataTransfer.files.length) measureFile(e.dataTransfer.files[0]);
  });
  document.getElementById("file").addEventListener("change", (e) => {
    if (e.target.files.length) measureFile(e.target.files[0]);
  });
}

document.getElementById("title").textContent = `Camera ${cameraId}`;
document.getElementById("calibrate-link").href = `/ui/calibrate.html?id=${enc}`;
setUpDrop();
drawCharts();
Mohe.ready().then(poll);
