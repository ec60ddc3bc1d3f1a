// hybridforce live force display: server-sent events in, <canvas> plots and numbers out.
// Forces arrive in newtons (the engine's estimates) and are shown in millinewtons.
// |F| and its σ: |F| = ‖F‖, σ|F| = √Σ (Fi/|F|)² σi² (first-order propagation).
"use strict";

(function () {
  const SERIES = [
    { id: "fx", k: 0, color: "#ff7a66" },
    { id: "fy", k: 1, color: "#7fd36e" },
    { id: "fz", k: 2, color: "#5aa9ff" },
    { id: "fmag", k: -1, color: "#f5c453" },
  ];
  const MAX_POINTS = 20000;
  const $ = (id) => document.getElementById(id);

  let windowS = 10;
  let data = [];          // slim estimates, oldest first
  let drawPending = false;

  // -- numbers ---------------------------------------------------------------------------
  const finite = (v) => typeof v === "number" && isFinite(v);
  const allFinite = (a) => Array.isArray(a) && a.every(finite);
  const magnitude = (f) => (allFinite(f) ? Math.hypot(f[0], f[1], f[2]) : null);

  function magnitudeStd(f, s) {
    if (!allFinite(f) || !allFinite(s)) return null;
    const m = magnitude(f);
    if (m === 0) return Math.hypot(s[0], s[1], s[2]) / Math.sqrt(3);
    return Math.sqrt(f.reduce((acc, v, i) => acc + (v / m) ** 2 * s[i] ** 2, 0));
  }

  // value (mN) of series k (0..2 a component, -1 the magnitude) of a force vector in N
  function valueOf(vector, k) {
    if (!Array.isArray(vector)) return null;
    const v = k >= 0 ? vector[k] : magnitude(vector);
    return finite(v) ? 1e3 * v : null;
  }

  function stdOf(e, k) {
    if (!Array.isArray(e.std_N)) return null;
    const s = k >= 0 ? e.std_N[k] : magnitudeStd(e.force_N, e.std_N);
    return finite(s) ? 1e3 * s : null;
  }

  const fmt = (v, digits) => (finite(v) ? v.toFixed(digits) : "–");

  // -- the text ------------------------------------------------------------------------------
  function showLatest() {
    const e = data[data.length - 1];
    if (!e) return;
    for (const s of SERIES) {
      $(s.id).textContent = fmt(valueOf(e.force_N, s.k), 2);
      const sd = stdOf(e, s.k);
      $(s.id + "-2sigma").textContent = fmt(sd === null ? null : 2 * sd, 2);
    }
    $("frame").textContent = String(e.frame);
    $("t").textContent = fmt(e.t, 3);
    $("latency").textContent = fmt(e.latency_ms, 1);
    const reason = $("reason");
    reason.hidden = e.valid;
    reason.textContent = e.valid ? "" : "invalid frame " + e.frame + ": " + (e.reason || "");

    const lat = data.map((d) => d.latency_ms).filter(finite).sort((a, b) => a - b);
    $("latency-p50").textContent = lat.length ? fmt(lat[Math.floor((lat.length - 1) / 2)], 1) : "–";
    const first = data[0];
    const span = finite(e.t) && finite(first.t) ? e.t - first.t : 0;
    $("rate").textContent = span > 0 ? fmt((data.length - 1) / span, 1) : "–";
  }

  function showStats(stats) {
    if (!stats) return;
    for (const key of ["dropped", "invalid", "rejected", "estimates"]) {
      if (key in stats) $(key).textContent = String(stats[key]);
    }
    document.body.classList.toggle("has-invalid", (stats.invalid || 0) > 0);
  }

  function setStatus(state, text) {
    $("status-dot").className = "dot " + state;
    $("status").textContent = text;
  }

  // -- the images -----------------------------------------------------------------------------
  // One PNG pixel per voxel; the box gets the view's physical aspect (width_mm / height_mm),
  // at most MAX_IMAGE_PX tall, and the pixels are stretched to fill it.
  const MAX_IMAGE_PX = 250;
  const extents = {};

  function fitImage(view) {
    const img = $(view);
    const mm = extents[view];
    const width = img.parentElement.clientWidth;
    if (!mm || !width) return;
    let w = width, h = (width * mm[0]) / mm[1];
    if (h > MAX_IMAGE_PX) { h = MAX_IMAGE_PX; w = (h * mm[1]) / mm[0]; }
    img.style.width = Math.round(w) + "px";
    img.style.height = Math.round(h) + "px";
  }

  // The newest frame shown per view: a slow older image never replaces a newer one. Every
  // load in flight is a promise, so that the page waits for the last images before it lets
  // the server go at the end of the stream.
  const shownFrame = { enface: -Infinity, bscan: -Infinity };
  const loading = new Set();

  function loadImage(view, frame) {
    const img = $(view);
    const next = new Image();
    const done = new Promise((resolve) => {
      next.onload = () => {
        if (frame >= shownFrame[view]) {
          shownFrame[view] = frame;
          img.src = next.src;
        }
        resolve();
      };
      next.onerror = () => resolve();
    });
    loading.add(done);
    done.then(() => loading.delete(done));
    next.src = "image/" + view + ".png?frame=" + frame;
  }

  function showImage(image) {
    if (!image) return;
    for (const view of ["enface", "bscan"]) {
      loadImage(view, image.frame);
      const mm = image[view + "_mm"];
      if (Array.isArray(mm) && mm.every(finite) && mm[0] > 0 && mm[1] > 0) {
        extents[view] = mm;
        $(view + "-size").textContent = mm[1].toFixed(2) + " × " + mm[0].toFixed(2) + " mm";
      } else {
        const shape = image.shape;  // no spacing: square voxels
        extents[view] = view === "enface" ? [shape[1], shape[2]] : [shape[0], shape[2]];
        $(view + "-size").textContent = "voxels, spacing unknown";
      }
      fitImage(view);
    }
  }

  // -- the plots -----------------------------------------------------------------------------
  function niceStep(span) {
    const raw = span / 4;
    const p = 10 ** Math.floor(Math.log10(raw));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }

  function sizeCanvas(canvas) {
    const ratio = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * ratio));
    const h = Math.max(1, Math.round(canvas.clientHeight * ratio));
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
    return ratio;
  }

  function yRange(points) {
    let lo = Infinity, hi = -Infinity;
    for (const p of points) {
      for (const v of [p.v, p.raw, p.truth]) {
        if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
      }
      // a prediction-only step (invalid frame) may have a huge band: drawn, but clipped
      if (p.valid && p.v !== null && p.s !== null) {
        lo = Math.min(lo, p.v - 2 * p.s);
        hi = Math.max(hi, p.v + 2 * p.s);
      }
    }
    if (!isFinite(lo)) { lo = -1; hi = 1; }
    const span = Math.max(hi - lo, 2);
    const mid = (hi + lo) / 2;
    return [mid - 0.56 * span, mid + 0.56 * span];
  }

  function pathOf(ctx, points, key, X, Y) {
    let open = false;
    ctx.beginPath();
    for (const p of points) {
      if (p[key] === null) { open = false; continue; }
      if (open) ctx.lineTo(X(p.t), Y(p[key])); else ctx.moveTo(X(p.t), Y(p[key]));
      open = true;
    }
  }

  function drawBand(ctx, points, X, Y, color) {
    ctx.fillStyle = color + "38";
    let run = [];
    const flush = () => {
      if (run.length > 1) {
        ctx.beginPath();
        run.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, X(p.t), Y(p.v + 2 * p.s)));
        for (let i = run.length - 1; i >= 0; i--) ctx.lineTo(X(run[i].t), Y(run[i].v - 2 * run[i].s));
        ctx.closePath();
        ctx.fill();
      }
      run = [];
    };
    for (const p of points) { if (p.v !== null && p.s !== null) run.push(p); else flush(); }
    flush();
  }

  function drawAxes(ctx, box, lo, hi, t0, ratio) {
    const { x0, x1, y0, y1 } = box;
    const Y = (v) => y1 - ((v - lo) / (hi - lo)) * (y1 - y0);
    ctx.font = 11 * ratio + "px system-ui, sans-serif";
    ctx.fillStyle = "#8b98a9";
    ctx.strokeStyle = "#263241";
    ctx.lineWidth = ratio;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    const step = niceStep(hi - lo);
    for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.strokeStyle = Math.abs(v) < step / 1e6 ? "#4a5a6e" : "#223040";
      ctx.beginPath(); ctx.moveTo(x0, y); ctx.lineTo(x1, y); ctx.stroke();
      ctx.fillText(fmt(v, step < 1 ? Math.min(3, -Math.floor(Math.log10(step))) : 0), x0 - 6 * ratio, y);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const tStep = windowS > 20 ? 5 : windowS > 8 ? 2 : 1;
    for (let s = 0; s <= windowS + 1e-9; s += tStep) {
      const x = Math.round(x1 - (s / windowS) * (x1 - x0)) + 0.5;
      ctx.strokeStyle = "#1d2936";
      ctx.beginPath(); ctx.moveTo(x, y0); ctx.lineTo(x, y1); ctx.stroke();
      ctx.fillText(s === 0 ? "0 s" : "−" + s, x, y1 + 4 * ratio);
    }
    return Y;
  }

  function drawPlot(series) {
    const canvas = $("plot-" + series.id);
    const ratio = sizeCanvas(canvas);
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    const last = data[data.length - 1];
    if (!last || !finite(last.t)) return;
    const t1 = last.t, t0 = t1 - windowS;
    const points = [];
    for (const e of data) {
      if (!finite(e.t) || e.t < t0) continue;
      points.push({ t: e.t, v: valueOf(e.force_N, series.k), s: stdOf(e, series.k),
                    raw: e.valid ? valueOf(e.raw_force_N, series.k) : null,
                    truth: valueOf(e.true_force_N, series.k), valid: e.valid });
    }
    const box = { x0: 46 * ratio, x1: canvas.width - 10 * ratio, y0: 8 * ratio,
                  y1: canvas.height - 20 * ratio };
    const [lo, hi] = yRange(points);
    const Y = drawAxes(ctx, box, lo, hi, t0, ratio);
    const X = (t) => box.x0 + ((t - t0) / windowS) * (box.x1 - box.x0);
    ctx.save();
    ctx.beginPath();
    ctx.rect(box.x0, box.y0, box.x1 - box.x0, box.y1 - box.y0);
    ctx.clip();
    ctx.fillStyle = "#ff4d4d30";
    for (const p of points) if (!p.valid) ctx.fillRect(X(p.t) - ratio, box.y0, 2 * ratio, box.y1 - box.y0);
    drawBand(ctx, points, X, Y, series.color);
    ctx.fillStyle = "#c9d4e2a0";
    for (const p of points) {
      if (p.raw === null) continue;
      ctx.beginPath(); ctx.arc(X(p.t), Y(p.raw), 1.6 * ratio, 0, 2 * Math.PI); ctx.fill();
    }
    ctx.lineJoin = "round";
    ctx.setLineDash([5 * ratio, 4 * ratio]);
    ctx.strokeStyle = "#e8edf3b0";
    ctx.lineWidth = 1.2 * ratio;
    pathOf(ctx, points, "truth", X, Y);
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.strokeStyle = series.color;
    ctx.lineWidth = 2 * ratio;
    pathOf(ctx, points, "v", X, Y);
    ctx.stroke();
    ctx.restore();
  }

  function draw() {
    drawPending = false;
    for (const s of SERIES) drawPlot(s);
  }

  function scheduleDraw() {
    if (!drawPending) { drawPending = true; requestAnimationFrame(draw); }
  }

  // -- the stream -------------------------------------------------------------------------------
  function addEstimates(estimates) {
    if (!estimates || !estimates.length) return;
    data.push(...estimates);
    const last = data[data.length - 1];
    if (finite(last.t)) {
      let cut = 0;
      while (cut < data.length && finite(data[cut].t) && data[cut].t < last.t - windowS) cut++;
      if (cut) data = data.slice(cut);
    }
    if (data.length > MAX_POINTS) data = data.slice(data.length - MAX_POINTS);
    showLatest();
    scheduleDraw();
  }

  const events = new EventSource("events");
  events.addEventListener("config", (ev) => {
    const config = JSON.parse(ev.data);
    windowS = config.window_s || windowS;
    $("title").textContent = config.title || "live force";
    document.title = "hybridforce · " + (config.title || "live force");
    data = [];
    setStatus("live", "live");
  });
  events.addEventListener("update", (ev) => {
    const update = JSON.parse(ev.data);
    addEstimates(update.estimates);
    showStats(update.stats);
    showImage(update.image);
  });
  let ended = false;
  events.addEventListener("end", (ev) => {
    ended = true;
    showStats(JSON.parse(ev.data).stats);
    // the server stays up until this page hangs up: hang up once the last images are in
    Promise.all([...loading]).then(() => {
      setStatus("ended", "stream ended");
      events.close();
    });
  });
  events.onerror = () => {
    if (ended) return;  // the server went first after the end: nothing more will come
    if (events.readyState !== EventSource.CLOSED) setStatus("connecting", "reconnecting…");
    else setStatus("ended", "disconnected");
  };
  window.addEventListener("resize", () => {
    fitImage("enface");
    fitImage("bscan");
    scheduleDraw();
  });
})();
