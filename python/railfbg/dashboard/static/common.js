// railfbg wayside dashboard: shared helpers (DOM building, formatting, the API call).
//
// Everything shown comes from alerts sent from the field, so values are written into the page
// with textContent / createTextNode only (never innerHTML), and links are built from
// encodeURIComponent'd ids: a hostile alert field stays text.
"use strict";

const STATUS_TEXT = {
  inspected: "Inspected",
  confirmed_defect: "Confirmed defect",
  false_alarm: "False alarm",
  known_feature: "Known feature",
  repaired: "Repaired",
};
// What each mark does to the fleet's track map (the collector folds marks into it).
const STATUS_HELP = {
  inspected: "looked at, no verdict; the map is unchanged",
  confirmed_defect: "a real defect; stays a defect site in the map",
  false_alarm: "no defect here; the map learns the place as a known feature",
  known_feature: "a joint, frog or switch; the map learns it as a known feature",
  repaired: "the defect was repaired; the map clears its defect site",
};
// The mark filter's choices: any, unmarked, then every mark.
const LABEL_CHOICES = { "": "any", none: "unmarked", ...Object.fromEntries(Object.entries(STATUS_TEXT).map(([k, v]) => [k, v.toLowerCase()])) };
const SOURCE_TEXT = { asset: "asset register", learned: "learned", marked: "marked", defect: "defect" };
const main = document.getElementById("main");

// -- small helpers ---------------------------------------------------------------------------

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    e.appendChild(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const SVG = "http://www.w3.org/2000/svg";
function svg(tag, attrs, ...children) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v !== null && v !== undefined) e.setAttribute(k, String(v));
  }
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined) continue;
    e.appendChild(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

function pad(n, w) {
  return String(n).padStart(w, "0");
}

// UTC ns -> "2026-12-14 20:42:35.123Z". ns exceed 2^53, so the sub-microsecond digits are
// already gone in a JSON number; milliseconds are all a person needs.
function fmtTime(ns) {
  if (ns === null || ns === undefined) return "";
  const d = new Date(ns / 1e6);
  return (
    `${d.getUTCFullYear()}-${pad(d.getUTCMonth() + 1, 2)}-${pad(d.getUTCDate(), 2)} ` +
    `${pad(d.getUTCHours(), 2)}:${pad(d.getUTCMinutes(), 2)}:${pad(d.getUTCSeconds(), 2)}Z`
  );
}

function ago(ns) {
  const s = Math.max(0, Date.now() / 1000 - ns / 1e9);
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  if (s < 129600) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}

function fmtM(m) {
  // 12345.6 -> "12 345.6 m": chainage is read in km + m on the track.
  const [i, f] = m.toFixed(1).split(".");
  return `${i.replace(/\B(?=(\d{3})+(?!\d))/g, "\u202f")}.${f} m`;
}

function fmtLatLon(lat, lon) {
  return lat === null || lat === undefined ? "" : `${lat.toFixed(6)}, ${lon.toFixed(6)}`;
}

// An alert is named by its key, "fleet/vehicle/id" (ids are per car): three path segments.
// Fleet and vehicle never hold "/", so the id is the rest; an odd id an older collector stored
// may hold "/" or "%", encoding keeps it one segment.
function keyPath(key) {
  const parts = key.split("/");
  if (parts.length < 3) return encodeURIComponent(key); // an old bare id
  return [parts[0], parts[1], parts.slice(2).join("/")].map(encodeURIComponent).join("/");
}

function alertHref(key) {
  return "/alerts/" + keyPath(key);
}

// The key of another alert of the same car (what "revises" names).
function sameCar(a, id) {
  return `${a.fleet}/${a.vehicle}/${id}`;
}

function kindBadge(kind) {
  return el("span", { class: `badge kind-${kind === "break" ? "break" : "crack"}` }, kind);
}

// An alert's place in its lifecycle (docs/alerts.md): nothing for an ordinary final alert.
function stageBadges(a) {
  const out = [];
  if (a.stage === "early") out.push(el("span", { class: "badge stage-early", title: "first look at a large impact; the full classification follows" }, "early"));
  if (a.stage === "withdrawn") out.push(el("span", { class: "badge stage-withdrawn", title: "the early alert it revises was not a defect" }, "withdrawn"));
  if (a.revised_by) {
    out.push(" ", el("a", { class: "badge stage-superseded", href: alertHref(a.revised_by_key), title: "concluded by a later alert" }, "superseded ›"));
  } else if (a.stage === "final" && a.revises) {
    out.push(el("a", { class: "badge stage-concludes", href: alertHref(sameCar(a, a.revises)), title: "concludes an early alert" }, "‹ concludes early"));
  }
  return out;
}

function labelBadge(status) {
  if (!status) return el("span", { class: "badge label-none" }, "unmarked");
  return el("span", { class: `badge label-${status}` }, STATUS_TEXT[status] || status);
}

function toast(text, bad) {
  const t = document.getElementById("toast");
  t.textContent = text;
  t.className = bad ? "toast bad" : "toast";
  t.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => (t.hidden = true), 4000);
}

async function api(path, opts) {
  const r = await fetch(path, opts);
  const ctype = r.headers.get("Content-Type") || "";
  const body = ctype.startsWith("application/json") ? await r.json() : await r.text();
  if (!r.ok) {
    const msg = body && body.error ? body.error.message : `HTTP ${r.status}`;
    const err = new Error(msg);
    err.status = r.status;
    throw err;
  }
  return body;
}

function query() {
  return new URLSearchParams(location.search);
}
