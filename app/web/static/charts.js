// Small canvas charts for the camera page: a histogram and a time series.
"use strict";

const PALETTE = ["#4fd1c5", "#f6ad55", "#9f7aea", "#f56565", "#48bb78", "#63b3ed", "#ed64a6", "#ecc94b"];

/** Bars of `values` (metres) in bins of `binM` from `lo` to `hi`. */
function drawHistogram(canvas, values, { lo = 0, hi = 2.5, binM = 0.05, colour = PALETTE[0] } = {}) {
  const { ctx, width, height } = Mohe.fitCanvas(canvas, 120);
  const bins = Math.round((hi - lo) / binM);
  const counts = new Array(bins).fill(0);
  for (const v of values) {
    const i = Math.floor((v - lo) / binM);
    if (i >= 0 && i < bins) counts[i] += 1;
  }
  const top = Math.max(1, ...counts);
  const pad = { l: 28, r: 6, t: 6, b: 18 };
  const w = (width - pad.l - pad.r) / bins;
  ctx.clearRect(0, 0, width, height);
  ctx.fillStyle = colour;
  counts.forEach((c, i) => {
    const h = (height - pad.t - pad.b) * (c / top);
    ctx.fillRect(pad.l + i * w + 0.5, height - pad.b - h, Math.max(1, w - 1), h);
  });
  ctx.fillStyle = "#8b9bab";
  ctx.font = "11px system-ui, sans-serif";
  for (let m = Math.ceil(lo * 2) / 2; m <= hi + 1e-9; m += 0.5) {
    const x = pad.l + ((m - lo) / binM) * w;
    const text = `${m.toFixed(1)}`;
    const tw = ctx.measureText(text).width;
    ctx.fillText(text, Math.min(x - tw / 2, width - tw), height - 4);
    ctx.fillRect(x, height - pad.b, 1, 3);
  }
  ctx.fillText(String(top), 2, pad.t + 9);
}

/** Lines of [t seconds, height m] points, one per series (a Map name -> points). */
function drawSeries(canvas, series, { spanS = 120 } = {}) {
  const { ctx, width, height } = Mohe.fitCanvas(canvas, 160);
  ctx.clearRect(0, 0, width, height);
  const now = performance.now() / 1000;
  const all = [...series.values()].flat();
  const pad = { l: 46, r: 8, t: 10, b: 24 };
  ctx.fillStyle = "#8b9bab";
  ctx.font = "11px system-ui, sans-serif";
  if (!all.length) {
    ctx.fillText("no settled track heights yet", pad.l, height / 2);
    return;
  }
  let lo = Math.min(...all.map((p) => p[1]));
  let hi = Math.max(...all.map((p) => p[1]));
  if (hi - lo < 0.2) { lo -= 0.1; hi += 0.1; }
  const x = (t) => pad.l + (1 - (now - t) / spanS) * (width - pad.l - pad.r);
  const y = (h) => height - pad.b - ((h - lo) / (hi - lo)) * (height - pad.t - pad.b);
  for (const h of [lo, (lo + hi) / 2, hi]) ctx.fillText(`${h.toFixed(2)} m`, 0, y(h) + 4);
  ctx.fillText(`−${spanS} s`, pad.l, height - 4);
  ctx.fillText("now", width - ctx.measureText("now").width - 2, height - 4);
  let k = 0;
  for (const points of series.values()) {
    ctx.strokeStyle = PALETTE[k % PALETTE.length];
    ctx.lineWidth = 2;
    ctx.beginPath();
    points.forEach(([t, h], i) => (i ? ctx.lineTo(x(t), y(h)) : ctx.moveTo(x(t), y(h))));
    ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; // a dot on the newest value: a one-frame track shows too
    const [t, h] = points[points.length - 1];
    ctx.beginPath();
    ctx.arc(x(t), y(h), 3, 0, 2 * Math.PI);
    ctx.fill();
    k += 1;
  }
}

window.Charts = { drawHistogram, drawSeries, PALETTE };
