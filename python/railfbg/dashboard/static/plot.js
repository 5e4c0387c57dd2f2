// railfbg wayside dashboard: plots and the line strip, as inline SVG built from the API's JSON.
"use strict";

// -- plots -----------------------------------------------------------------------------------

function niceTicks(lo, hi, n) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / n;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9 * span; t += step) out.push(Math.abs(t) < step * 1e-9 ? 0 : t);
  return out;
}

function fmtTick(v) {
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1000 || a < 0.01) return v.toExponential(0);
  return String(Number(v.toPrecision(3)));
}

// One panel: series of y values (null = no value) on a shared x axis.
function plot({ title, unit, xs, series, hlines, event, height, xlabel, ymin, width }) {
  const W = width, H = height, L = 56, R = 10, T = 22, B = xlabel ? 34 : 14;
  let lo = ymin !== undefined ? ymin : Infinity, hi = -Infinity;
  for (const s of series) for (const v of s.y) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  for (const h of hlines || []) { lo = Math.min(lo, h.y); hi = Math.max(hi, h.y * 1.15); }
  if (!isFinite(lo) || !isFinite(hi)) { lo = 0; hi = 1; }
  if (hi - lo < 1e-12) { hi = lo + 1; }
  const pad = ymin !== undefined ? 0 : (hi - lo) * 0.06;
  lo -= pad; hi += (hi - lo) * 0.04;
  const x0 = xs[0], x1 = xs[xs.length - 1] || x0 + 1;
  const X = (x) => L + ((x - x0) / (x1 - x0 || 1)) * (W - L - R);
  const Y = (y) => T + (1 - (y - lo) / (hi - lo)) * (H - T - B);
  const g = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, class: "plot", role: "img", "aria-label": title });
  g.appendChild(svg("text", { x: L, y: 15, class: "plot-title" }, title));
  g.appendChild(svg("text", { x: W - R, y: 15, class: "plot-unit", "text-anchor": "end" }, unit));
  for (const t of niceTicks(lo, hi, 3)) {
    g.appendChild(svg("line", { x1: L, x2: W - R, y1: Y(t), y2: Y(t), class: t === 0 ? "zero" : "grid" }));
    g.appendChild(svg("text", { x: L - 6, y: Y(t) + 4, class: "ticklabel", "text-anchor": "end" }, fmtTick(t)));
  }
  for (const t of niceTicks(x0, x1, Math.max(3, Math.round(W / 110)))) {
    g.appendChild(svg("line", { x1: X(t), x2: X(t), y1: T, y2: H - B, class: "grid" }));
    if (xlabel) g.appendChild(svg("text", { x: X(t), y: H - B + 15, class: "ticklabel", "text-anchor": "middle" }, fmtTick(t)));
  }
  if (xlabel) g.appendChild(svg("text", { x: W - R, y: H - 3, class: "plot-unit", "text-anchor": "end" }, xlabel));
  for (const h of hlines || []) {
    g.appendChild(svg("line", { x1: L, x2: W - R, y1: Y(h.y), y2: Y(h.y), class: h.cls }));
    g.appendChild(svg("text", { x: W - R - 4, y: Y(h.y) - 4, class: "ticklabel thr-label", "text-anchor": "end" }, h.text));
  }
  if (event !== null && event !== undefined && event >= x0 && event <= x1) {
    g.appendChild(svg("line", { x1: X(event), x2: X(event), y1: T, y2: H - B, class: "event" }));
  }
  for (const s of series) {
    let d = "", pen = false;
    for (let i = 0; i < s.y.length; i++) {
      const v = s.y[i];
      if (v === null) { pen = false; continue; }
      if (s.stems) {
        // Thresholded values are zero except where the scale crossed its threshold: draw those
        // samples as stems so that a single crossing is as visible as a run of them.
        if (v > 0) d += `M${X(xs[i]).toFixed(1)} ${Y(0).toFixed(1)}V${Y(v).toFixed(1)}`;
        continue;
      }
      d += `${pen ? "L" : "M"}${X(xs[i]).toFixed(1)} ${Y(v).toFixed(1)}`;
      pen = true;
    }
    g.appendChild(svg("path", { d: d || "M0 0", class: s.cls }));
  }
  g.appendChild(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, class: "frame" }));
  return g;
}

// Plots and the line strip are drawn at the width they are shown at, so that text stays
// legible on a phone instead of being scaled down with a fixed viewBox.
function drawWidth(inset) {
  const cs = getComputedStyle(main);
  const inner = main.clientWidth - parseFloat(cs.paddingLeft) - parseFloat(cs.paddingRight);
  return Math.max(260, Math.floor(inner - inset));
}

function signalPlots(sig) {
  if (!sig.n) return el("p", { class: "muted" }, "This alert carries no signal excerpt.");
  const width = drawWidth(34);
  // Milliseconds from the detection when it lies in the excerpt, else from the first sample.
  const origin = sig.event_s !== null ? sig.event_s : 0;
  const xs = sig.accel_mps2.map((_, i) => (i / sig.fs_hz - origin) * 1000);
  const xlabel = sig.event_s !== null ? "ms from detection" : "ms from excerpt start";
  const ev = sig.event_s !== null ? 0 : null;
  const panels = [
    plot({ title: "Vertical acceleration", unit: "m/s\u00b2", xs, series: [{ y: sig.accel_mps2, cls: "accel" }], event: ev, height: 200, xlabel, width }),
  ];
  for (const s of sig.scales) {
    const mag = s.detail.map((v) => (v === null ? null : Math.abs(v)));
    panels.push(
      plot({
        title:
          width < 560
            ? `Scale ${s.level}, T${s.level} = ${s.threshold.toFixed(1)} m/s\u00b2`
            : `Scale ${s.level}: |d${s.level}| and its crossings of T${s.level} = ${s.threshold.toFixed(2)} m/s\u00b2`,
        unit: "",
        xs,
        series: [
          { y: mag, cls: "detail" },
          { y: s.thresholded, cls: "thresholded", stems: true },
        ],
        hlines: [{ y: s.threshold, cls: "threshold", text: `T${s.level}` }],
        event: ev,
        height: s.level === sig.scales.length ? 140 : 110,
        xlabel: s.level === sig.scales.length ? xlabel : null,
        ymin: 0,
        width,
      }),
    );
  }
  return el(
    "div",
    { class: "plots" },
    panels,
    el(
      "p",
      { class: "muted small" },
      `${sig.n} samples at ${sig.fs_hz} Hz. Scales: ${sig.wavelet} cascade recomputed from the excerpt, each aligned by its delay; ` +
        "grey: |detail|; red: the thresholded scale (|detail| where it reaches the dashed threshold, paper eq. 18-19, in m/s\u00b2); gaps: the cascade's warm-up.",
    ),
  );
}

function lineStrip(sites, features) {
  // The line as one axis of chainage; every alert site a mark on it (sites of other fleets share
  // the axis: odometers are line chainage), the fleet map's known features as grey ticks below.
  features = features || [];
  const W = drawWidth(14), H = 70, L = 20, R = 20;
  const xs = [...sites.map((s) => s.odometer_m), ...features.map((f) => f.chainage_m)];
  let lo = Math.min(...xs), hi = Math.max(...xs);
  if (hi - lo < 100) { lo -= 50; hi += 50; }
  const span = hi - lo;
  lo -= span * 0.03; hi += span * 0.03;
  const x = (m) => L + ((m - lo) / (hi - lo)) * (W - L - R);
  const g = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, class: "strip", role: "img", "aria-label": "sites along the line" });
  g.appendChild(svg("line", { x1: L, x2: W - R, y1: 30, y2: 30, class: "rail" }));
  for (const t of niceTicks(lo, hi, Math.max(3, Math.round(W / 140)))) {
    g.appendChild(svg("line", { x1: x(t), x2: x(t), y1: 26, y2: 34, class: "tick" }));
    g.appendChild(svg("text", { x: x(t), y: 55, class: "ticklabel", "text-anchor": "middle" }, `${(t / 1000).toFixed(span < 5000 ? 2 : 1)} km`));
  }
  for (const f of features) {
    g.appendChild(
      svg("rect", { x: x(f.chainage_m) - 1, y: 36, width: 2, height: 8, class: `feature-mark source-${f.source}` }, svg("title", {}, `${fmtM(f.chainage_m)} \u00b7 ${f.kind} (${f.source})`)),
    );
  }
  for (const s of sites) {
    const status = s.label ? s.label.status : "none";
    const r = 5 + Math.min(8, s.passes * 1.5);
    const mark = svg(
      "circle",
      { cx: x(s.odometer_m), cy: 30, r, class: `site-mark kind-${s.kind} mark-${status}${s.confirmed ? " confirmed" : ""}${s.side === "known" ? " known" : ""}` },
      svg("title", {}, `${fmtM(s.odometer_m)} \u00b7 ${s.kind} \u00b7 ${s.vehicles} vehicles, ${s.passes} passes`),
    );
    mark.addEventListener("click", () => {
      const row = document.getElementById("site-" + s.site_id);
      if (row) row.scrollIntoView({ behavior: "smooth", block: "center" });
    });
    g.appendChild(mark);
  }
  return g;
}
