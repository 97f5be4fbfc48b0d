// Fleet page: one card per camera, updated live by polling /cameras and each camera's
// latest result and frame (only when its frame counter moved).
"use strict";

const POLL_MS = 1000;
const THUMB_WIDTH = 480;
const seen = new Map(); // camera id -> frames_processed last drawn

function card(camera) {
  let node = document.querySelector(`.card[data-camera="${CSS.escape(camera.id)}"]`);
  if (node) return node;
  const id = encodeURIComponent(camera.id);
  node = Mohe.el("article", { class: "card", "data-camera": camera.id });
  node.innerHTML = `
    <header><h2><a class="name"></a></h2><span class="badge status"></span>
      <a class="calibrate" title="check and edit the calibration">calibration</a></header>
    <p class="problem" hidden></p>
    <div class="thumb empty">no frame yet</div>
    <div class="stats">
      <span>fps <b class="fps">0</b></span><span>frames <b class="frames">0</b></span>
      <span>dropped <b class="drops">0</b></span><span class="source"></span>
    </div>
    <ul class="objects"></ul>`;
  const name = node.querySelector(".name");
  name.textContent = camera.id;
  name.href = `/ui/camera.html?id=${id}`;
  node.querySelector(".calibrate").href = `/ui/calibrate.html?id=${id}`;
  document.getElementById("cards").append(node);
  return node;
}

function showObjects(node, result) {
  const list = node.querySelector(".objects");
  const objects = result.objects.filter((o) => o.in_roi !== false || o.height_m !== null);
  const items = objects.slice(0, 8).map((o) => {
    const track = o.track_id !== null && o.track_id !== undefined ? ` #${o.track_id}` : "";
    const dist = o.distance_m !== null ? ` · ${Mohe.fmt(o.distance_m, 1)} m away` : "";
    return Mohe.el("li", {},
      Mohe.el("span", { text: `${o.label}${track}` }),
      Mohe.el("span", { class: "h", text: `${Mohe.heightText(o)}${dist}` }));
  });
  if (!items.length) items.push(Mohe.el("li", { class: "muted", text: "no objects in the last frame" }));
  list.replaceChildren(...items);
}

async function refreshCamera(camera) {
  const node = card(camera);
  const badge = node.querySelector(".status");
  const problem = Mohe.cameraProblem(camera);
  const state = problem ? problem.level : camera.frames_processed ? "ready" : "idle";
  badge.textContent = problem ? problem.badge : state === "idle" ? "ready · idle" : "ready";
  badge.className = `badge status ${state}`;
  const line = node.querySelector(".problem");
  line.className = `problem ${problem ? problem.level : ""}`;
  line.textContent = problem ? problem.text : "";
  line.hidden = !problem;
  node.querySelector(".fps").textContent = Mohe.fmt(camera.fps_recent, 1);
  node.querySelector(".frames").textContent = camera.frames_processed;
  node.querySelector(".drops").textContent = camera.frames_dropped;
  const source = camera.source;
  node.querySelector(".source").textContent = source ? `source ${source.state}` : "";
  if (camera.status !== "ready" || !camera.frames_processed) return;
  if (seen.get(camera.id) === camera.frames_processed) return;
  seen.set(camera.id, camera.frames_processed);
  const id = encodeURIComponent(camera.id);
  const result = await Mohe.apiJson(`/cameras/${id}/latest`);
  showObjects(node, result);
  let img = node.querySelector("img.thumb");
  if (!img) {
    img = Mohe.el("img", { class: "thumb", alt: `latest annotated frame of ${camera.id}` });
    node.querySelector(".thumb").replaceWith(img);
  }
  await Mohe.showJpeg(img, `/cameras/${id}/frame.jpg?annotated=true&width=${THUMB_WIDTH}`);
}

async function poll() {
  const message = document.getElementById("message");
  try {
    const list = await Mohe.apiJson("/cameras");
    await Promise.all(list.cameras.map(refreshCamera));
    message.textContent = "";
    document.getElementById("updated").textContent =
      `${list.cameras.length} camera(s) · updated ${new Date().toLocaleTimeString()}`;
  } catch (error) {
    message.textContent = `Cannot reach the service: ${error.message}`;
  }
  setTimeout(poll, POLL_MS);
}

Mohe.ready().then(poll);
