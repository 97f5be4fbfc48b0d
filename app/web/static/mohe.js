// mohe web UI: what every page shares — API calls with the key, sockets with tickets, drawing.
"use strict";

const KEY_NAME = "mohe.apiKey";

/** The API key typed once this session (sessionStorage: gone when the tab closes). */
function apiKey() {
  return sessionStorage.getItem(KEY_NAME);
}

let keyRequest = null;
let keyRefused = false; // the last key sent was refused, and no request has succeeded since
const WRONG_KEY = "Wrong key: the server refused it. Type the key again.";

/** Ask for the API key in a modal form; resolves once the user submits one. */
function askForKey(reason) {
  if (keyRequest) return keyRequest;
  keyRequest = new Promise((resolve) => {
    const dialog = document.createElement("dialog");
    dialog.id = "key-dialog";
    dialog.innerHTML = `
      <form method="dialog">
        <p>This server needs its API key (<code>MOHE_API_KEY</code>).</p>
        <p class="error-text"></p>
        <p><input type="password" name="key" autocomplete="current-password" required
                  placeholder="API key"> <button class="primary" value="ok">Use key</button></p>
        <p class="muted">Kept for this browser tab only (sessionStorage).</p>
      </form>`;
    dialog.querySelector(".error-text").textContent = reason || "";
    document.body.append(dialog);
    dialog.addEventListener("close", () => {
      const value = dialog.querySelector("input").value.trim();
      dialog.remove();
      keyRequest = null;
      if (value) sessionStorage.setItem(KEY_NAME, value);
      resolve(value);
    });
    dialog.showModal();
  });
  return keyRequest;
}

/** An error body of the service: {error, detail} with the HTTP status. */
class ApiError extends Error {
  constructor(status, body) {
    super(body && body.detail ? body.detail : `HTTP ${status}`);
    this.status = status;
    this.code = body && body.error;
  }
}

/**
 * fetch() against this server with the API key; on 401 asks for the key and retries.
 * Returns the Response for 2xx, throws ApiError otherwise.
 */
async function api(path, options = {}) {
  for (let attempt = 0; attempt < 3; attempt += 1) {
    const headers = new Headers(options.headers || {});
    const key = apiKey();
    if (key) headers.set("X-API-Key", key);
    const response = await fetch(path, { ...options, headers });
    if (response.status === 401) {
      sessionStorage.removeItem(KEY_NAME);
      keyRefused = keyRefused || Boolean(key);
      await askForKey(keyRefused ? WRONG_KEY : "");
      continue;
    }
    keyRefused = false;
    if (!response.ok) {
      let body = null;
      try { body = await response.json(); } catch (_) { /* not JSON */ }
      throw new ApiError(response.status, body);
    }
    return response;
  }
  throw new ApiError(401, { error: "unauthorized", detail: "no valid API key given" });
}

/**
 * Ask for the key before the first data request when the server needs one, so a page
 * that opens with a key configured makes no refused request at all.
 */
async function ready() {
  const config = await (await fetch("/web-config")).json();
  if (config.auth && !apiKey()) await askForKey("");
  return config;
}

async function apiJson(path, options = {}) {
  return (await api(path, options)).json();
}

/** POST/PUT a JSON body and return the JSON answer. */
async function sendJson(method, path, body) {
  return apiJson(path, {
    method, body: JSON.stringify(body), headers: { "Content-Type": "application/json" },
  });
}

/**
 * A WebSocket to this server, authenticated by a single-use ticket passed as a
 * subprotocol (never the key in the URL).
 */
async function openSocket(path) {
  const { protocols } = await sendJson("POST", "/ws-ticket", {});
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const socket = new WebSocket(`${scheme}//${location.host}${path}`, protocols);
  socket.binaryType = "arraybuffer";
  await new Promise((resolve, reject) => {
    socket.addEventListener("open", resolve, { once: true });
    socket.addEventListener("close", (e) => reject(new Error(e.reason || `closed (${e.code})`)), { once: true });
  });
  return socket;
}

/** Swap an <img>'s picture for a fetched JPEG, freeing the previous blob URL. */
async function showJpeg(img, path) {
  const blob = await (await api(path)).blob();
  const url = URL.createObjectURL(blob);
  const old = img.dataset.blobUrl;
  img.src = url;
  img.dataset.blobUrl = url;
  if (old) URL.revokeObjectURL(old);
}

function fmt(value, digits = 2) {
  return value === null || value === undefined || Number.isNaN(value) ? "–" : Number(value).toFixed(digits);
}

/** Every reason the API gives for an object without a height, in words. */
const REASON_WORDS = Object.freeze({
  invalid_box: "unusable box",
  foot_above_horizon: "feet above the horizon",
  behind_camera: "behind the camera",
  head_behind_camera: "head behind the camera",
  outside_roi: "outside the ROI",
  negative_height: "head below the feet",
  not_measurable: "not measurable",
  implausible_height: "implausible height for its class",
  box_too_small: "box too small to measure",
  duplicate: "duplicate of another box",
  held: "held by a person",
});

/** A reason code in words (a code this page does not know: its underscores as spaces). */
function reasonText(code) {
  if (!code) return "not measured";
  return REASON_WORDS[code] || String(code).replaceAll("_", " ");
}

/** "1.74 ± 0.02 m", or the reason it has no height. */
function heightText(obj) {
  if (obj.height_m === null || obj.height_m === undefined) return reasonText(obj.reason);
  return `${fmt(obj.height_m)} ± ${fmt(obj.height_sigma_m)} m`;
}

/** When a failing source tries again: "retry in 12 s", "retrying now" or "no more retries". */
function retryText(source) {
  const left = source.next_retry_in_s;
  if (left === null || left === undefined) return "no more retries";
  return left >= 0.5 ? `retry in ${Math.ceil(left)} s` : "retrying now";
}

/**
 * What is wrong with a camera, in words: {level: "error" | "warn", text, badge}, or null
 * when nothing is. The reason strings are the server's own.
 */
function cameraProblem(camera) {
  if (camera.status === "error") {
    return { level: "error", badge: "profile error", text: `profile error: ${camera.error || "unknown"}` };
  }
  const source = camera.source;
  if (source && (source.state === "error" || source.state === "reconnecting")) {
    const what = source.state === "error" ? "source error" : "source lost";
    return {
      level: source.state === "error" ? "error" : "warn",
      badge: source.state === "error" ? "source error" : "reconnecting",
      text: `${what}: ${source.reason || "no reason given"} · ${retryText(source)}`,
    };
  }
  return null;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === "text") node.textContent = value;
    else node.setAttribute(name, value);
  }
  node.append(...children);
  return node;
}

function queryParam(name) {
  return new URLSearchParams(location.search).get(name);
}

/** Size a canvas's backing store to its displayed size (crisp lines on any screen). */
function fitCanvas(canvas, height) {
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth;
  canvas.width = Math.round(width * ratio);
  canvas.height = Math.round(height * ratio);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return { ctx, width, height };
}

/** Draw per-frame results (boxes, foot–head lines, heights) over an image on a canvas. */
function drawObjects(ctx, objects, scale) {
  ctx.lineWidth = 2;
  ctx.font = "13px system-ui, sans-serif";
  for (const obj of objects) {
    const [x1, y1, x2, y2] = obj.box.map((v) => v * scale);
    const measured = obj.height_m !== null && obj.height_m !== undefined;
    ctx.strokeStyle = measured ? "#3cc83c" : "#a0a0a0";
    ctx.strokeRect(x1, y1, x2 - x1, y2 - y1);
    const text = measured ? `${obj.label} ${fmt(obj.height_m)} m` : `${obj.label} (${reasonText(obj.reason)})`;
    const w = ctx.measureText(text).width + 6;
    ctx.fillStyle = "rgba(0,0,0,.65)";
    ctx.fillRect(x1, Math.max(0, y1 - 17), w, 17);
    ctx.fillStyle = "#fff";
    ctx.fillText(text, x1 + 3, Math.max(12, y1 - 4));
  }
}

window.Mohe = {
  ready, api, apiJson, sendJson, openSocket, showJpeg, fmt, heightText, el, queryParam, fitCanvas,
  drawObjects, ApiError, REASON_WORDS, reasonText, retryText, cameraProblem,
};
