// railfbg wayside dashboard: the pages, marking, live updates. No framework, no build step,
// nothing from the network but this server's own API; common.js and plot.js load first.
"use strict";

const AUTH_KEY = "railfbg-dashboard-auth";
let health = null;
let refresh = () => {};

// -- marking and sign-in ---------------------------------------------------------------------

function authHeader() {
  return sessionStorage.getItem(AUTH_KEY);
}

function askCredentials(why) {
  const dlg = document.getElementById("auth");
  const form = document.getElementById("auth-form");
  const scheme = health && health.auth_scheme === "basic" ? "basic" : "bearer";
  for (const l of form.querySelectorAll("label[data-scheme]")) {
    l.hidden = l.dataset.scheme !== scheme;
  }
  document.getElementById("auth-why").textContent = why || "";
  return new Promise((resolve) => {
    const cancelled = () => {
      form.removeEventListener("submit", done);
      dlg.removeEventListener("cancel", cancelled);
      form.reset();
      resolve(false);
    };
    const done = (ev) => {
      ev.preventDefault();
      form.removeEventListener("submit", done);
      dlg.removeEventListener("cancel", cancelled);
      const ok = ev.submitter && ev.submitter.value === "ok";
      if (ok) {
        const f = new FormData(form);
        const value =
          scheme === "basic"
            ? "Basic " + btoa(unescape(encodeURIComponent(`${f.get("user")}:${f.get("password")}`)))
            : "Bearer " + f.get("token");
        sessionStorage.setItem(AUTH_KEY, value);
      }
      form.reset();
      dlg.close();
      updateSignin();
      resolve(ok);
    };
    form.addEventListener("submit", done);
    dlg.addEventListener("cancel", cancelled); // Escape
    dlg.showModal();
  });
}

function updateSignin() {
  const b = document.getElementById("signin");
  b.hidden = !(health && health.auth_required);
  b.textContent = authHeader() ? "Sign out" : "Sign in";
}

document.getElementById("signin").addEventListener("click", () => {
  if (authHeader()) {
    sessionStorage.removeItem(AUTH_KEY);
    updateSignin();
    toast("Signed out");
  } else {
    askCredentials("");
  }
});

async function mark(siteId, status, note) {
  for (let attempt = 0; attempt < 2; attempt++) {
    const headers = { "Content-Type": "application/json" };
    const auth = authHeader();
    if (auth) headers.Authorization = auth;
    try {
      await api(`/api/sites/${encodeURIComponent(siteId)}/label`, {
        method: "POST",
        headers,
        body: JSON.stringify({ status, note: note || "" }),
      });
      toast(`Marked: ${STATUS_TEXT[status]}`);
      // The note went with the mark; the refreshed row shows it, the input starts empty.
      for (const m of document.querySelectorAll(".marks")) {
        if (m.dataset.site === siteId) m.querySelector(".note").value = "";
      }
      refresh();
      return true;
    } catch (e) {
      if (e.status === 401 && attempt === 0) {
        sessionStorage.removeItem(AUTH_KEY);
        if (await askCredentials("Marking needs credentials on this server.")) continue;
        return false;
      }
      toast(`Not marked: ${e.message}`, true);
      return false;
    }
  }
  return false;
}

function markControls(site) {
  const note = el("input", {
    class: "note",
    type: "text",
    maxlength: 500,
    placeholder: "note (optional)",
    "aria-label": "note",
  });
  const buttons = Object.entries(STATUS_TEXT).map(([status, text]) =>
    el(
      "button",
      {
        type: "button",
        class: `mark mark-${status}`,
        "data-status": status,
        "aria-pressed": site.label && site.label.status === status ? "true" : "false",
        title: STATUS_HELP[status],
        onclick: () => mark(site.site_id, status, note.value),
      },
      text,
    ),
  );
  const current = site.label
    ? el(
        "div",
        { class: "muted small" },
        `${STATUS_TEXT[site.label.status]} ${ago(site.label.labelled_ns)}`,
        site.label.by ? ` by ${site.label.by}` : "",
        site.label.note ? ` \u2014 \u201c${site.label.note}\u201d` : "",
      )
    : null;
  return el("div", { class: "marks", "data-site": site.site_id }, el("div", { class: "row" }, buttons), note, current);
}

// -- filters ---------------------------------------------------------------------------------

const TIME_WINDOWS = { "": "any time", "1h": "last hour", "24h": "last 24 h", "7d": "last 7 days", "30d": "last 30 days", custom: "from \u2013 to (UTC)" };
const WINDOW_MS = { "1h": 3600e3, "24h": 86400e3, "7d": 7 * 86400e3, "30d": 30 * 86400e3 };

function select(name, options, value) {
  return el(
    "select",
    { name, "aria-label": name },
    Object.entries(options).map(([v, t]) => el("option", { value: v, selected: v === value }, t)),
  );
}

function filterForm(fields, onchange) {
  const form = el("form", { class: "filters", onsubmit: (e) => e.preventDefault() }, fields);
  form.addEventListener("change", () => {
    const q = new URLSearchParams();
    for (const [k, v] of new FormData(form)) if (v) q.set(k, v);
    history.replaceState(null, "", location.pathname + (q.toString() ? "?" + q : ""));
    onchange();
  });
  return form;
}

function apiParams(allowed) {
  const q = query();
  const out = new URLSearchParams();
  for (const k of allowed) if (q.get(k)) out.set(k, q.get(k));
  const w = q.get("window");
  if (w && WINDOW_MS[w] && allowed.includes("window")) {
    out.set("since_ns", String((BigInt(Date.now()) - BigInt(WINDOW_MS[w])) * 1000000n));
  }
  if (w === "custom" && allowed.includes("window")) {
    // datetime-local values carry no zone; the page shows UTC everywhere, so read them as UTC.
    for (const [name, param] of [["from", "since_ns"], ["to", "until_ns"]]) {
      const ms = q.get(name) ? Date.parse(q.get(name) + "Z") : NaN;
      if (!Number.isNaN(ms)) out.set(param, String(BigInt(ms) * 1000000n));
    }
  }
  out.delete("window");
  return out;
}

// -- alerts list -----------------------------------------------------------------------------

function alertsPage() {
  const q = query();
  const vehicles = el("datalist", { id: "vehicles" });
  const form = filterForm(
    [
      el("label", {}, "Kind ", select("kind", { "": "any", crack: "crack", break: "break" }, q.get("kind") || "")),
      el(
        "label",
        {},
        "Vehicle ",
        el("input", { name: "vehicle", list: "vehicles", value: q.get("vehicle") || "", placeholder: "any", size: 10 }),
      ),
      el("label", {}, "Time ", select("window", TIME_WINDOWS, q.get("window") || "")),
      el("label", { class: "custom-time" }, "From ", el("input", { type: "datetime-local", name: "from", value: q.get("from") || "", step: 1 })),
      el("label", { class: "custom-time" }, "To ", el("input", { type: "datetime-local", name: "to", value: q.get("to") || "", step: 1 })),
      el("label", {}, "Confirmed ", select("confirmed", { "": "any", true: "yes (\u2265 2 vehicles)", false: "no" }, q.get("confirmed") || "")),
      el(
        "label",
        {},
        "Mark ",
        select("label", LABEL_CHOICES, q.get("label") || ""),
      ),
      el("label", {}, "Stage ", select("stage", { "": "any", early: "early", final: "final", withdrawn: "withdrawn" }, q.get("stage") || "")),
      el("label", {}, "Standing ", select("current", { "": "any", true: "standing now", false: "superseded or withdrawn" }, q.get("current") || "")),
      vehicles,
    ],
    () => {
      showCustom();
      load(true);
    },
  );
  const showCustom = () => {
    const custom = form.querySelector("select[name=window]").value === "custom";
    for (const l of form.querySelectorAll(".custom-time")) l.hidden = !custom;
  };
  showCustom();
  const summary = el("p", { class: "summary muted" }, "loading\u2026");
  const tbody = el("tbody", { id: "alert-rows" });
  const table = el(
    "table",
    { class: "list alerts" },
    el(
      "thead",
      {},
      el("tr", {}, ["Detected (UTC)", "Vehicle", "Kind", "Score", "Odometer", "Speed", "Site"].map((h) => el("th", {}, h))),
    ),
    tbody,
  );
  main.replaceChildren(el("h1", {}, "Alerts"), form, summary, el("div", { class: "scroll" }, table));
  let lastSeq = null;

  async function load(reset) {
    let data;
    try {
      data = await api("/api/alerts?" + apiParams(["kind", "vehicle", "window", "confirmed", "label", "fleet", "stage", "current"]));
    } catch (e) {
      summary.textContent = `Could not load alerts: ${e.message}`;
      summary.className = "summary bad";
      return;
    }
    summary.className = "summary muted";
    summary.textContent =
      `${data.matched} of ${data.total} alerts` + (data.matched > data.alerts.length ? `, newest ${data.alerts.length} shown` : "");
    vehicles.replaceChildren(...data.vehicles.map((v) => el("option", { value: v })));
    const fresh = reset || lastSeq === null ? -1 : lastSeq;
    tbody.replaceChildren(
      ...data.alerts.map((a) =>
        el(
          "tr",
          {
            class: [a.seq > fresh && fresh >= 0 ? "fresh" : "", a.revised_by ? "superseded" : "", a.stage === "withdrawn" ? "withdrawn" : ""].join(" ").trim() || null,
            "data-id": a.id,
            "data-key": a.key,
            "data-kind": a.kind,
            "data-stage": a.stage,
          },
          el("td", { "data-h": "Detected" }, el("a", { href: alertHref(a.key) }, fmtTime(a.detected_ns)), el("div", { class: "muted small" }, ago(a.detected_ns))),
          el("td", { "data-h": "Vehicle" }, a.vehicle, el("span", { class: "muted" }, ` ${a.side}`)),
          el("td", { "data-h": "Kind" }, kindBadge(a.kind), " ", ...stageBadges(a)),
          el("td", { "data-h": "Score", class: "num" }, a.score.toFixed(2)),
          el("td", { "data-h": "Odometer", class: "num" }, fmtM(a.odometer_m)),
          el("td", { "data-h": "Speed", class: "num" }, `${(a.speed_mps * 3.6).toFixed(0)} km/h`),
          a.site_id === null
            ? el("td", { "data-h": "Site", class: "muted" }, "\u2014")
            : el(
                "td",
                { "data-h": "Site" },
                a.confirmed ? el("span", { class: "badge confirmed" }, "confirmed") : el("span", { class: "badge single" }, "1 vehicle"),
                " ",
                labelBadge(a.label),
              ),
        ),
      ),
    );
    if (!data.alerts.length) tbody.replaceChildren(el("tr", {}, el("td", { colspan: 7, class: "muted empty" }, "No alerts match.")));
    lastSeq = data.seq;
  }
  refresh = () => load(false);
  load(true);
}

// -- sites -----------------------------------------------------------------------------------

// Which side of the Sites page a site is on, and why, in words.
function siteSide(site) {
  const m = site.map_site;
  const where = m ? ` ${m.kind} at ${fmtM(m.chainage_m)} (${SOURCE_TEXT[m.source] || m.source})` : "";
  if (site.reopened) return `defect site: alerted again since marked ${STATUS_TEXT[site.label.status].toLowerCase()}${m ? "; map:" + where : ""}`;
  if (site.side === "known") {
    return site.known_by === "mark" ? `known feature (marked)${m ? "; map:" + where : ""}` : `known feature: on${where}`;
  }
  return m ? `defect site; map:${where}` : "defect site";
}

function sitesPage() {
  const q = query();
  const form = filterForm(
    [
      el("label", {}, "Kind ", select("kind", { "": "any", crack: "crack", break: "break" }, q.get("kind") || "")),
      el("label", {}, "Confirmed ", select("confirmed", { "": "any", true: "yes (\u2265 2 vehicles)", false: "no" }, q.get("confirmed") || "")),
      el(
        "label",
        {},
        "Mark ",
        select("label", LABEL_CHOICES, q.get("label") || ""),
      ),
      el("label", {}, "Known from ", select("source", { "": "any", asset: "asset register", learned: "learned", marked: "marked" }, q.get("source") || "")),
    ],
    () => load(),
  );
  const summary = el("p", { class: "summary muted" }, "loading\u2026");
  const mapState = el("p", { class: "map-state muted small" });
  const strip = el("div", { class: "strip-wrap" });
  const siteHead = () => el("thead", {}, el("tr", {}, ["Position", "Kind", "Seen by", "First / last seen", "State", "Mark"].map((h) => el("th", {}, h))));
  const tbody = el("tbody", { id: "site-rows" });
  const table = el("table", { class: "list sites" }, siteHead(), tbody);
  const knownBody = el("tbody", { id: "known-site-rows" });
  const knownTable = el("table", { class: "list sites known" }, siteHead(), knownBody);
  const featureBody = el("tbody", { id: "feature-rows" });
  const featureTable = el(
    "table",
    { class: "list features" },
    el("thead", {}, el("tr", {}, ["Chainage", "Rail", "Kind", "Source", "Runs seen", "Confidence", "Last seen", "Alert sites"].map((h) => el("th", {}, h)))),
    featureBody,
  );
  const knownSummary = el("p", { class: "summary muted" });
  const featureSummary = el("p", { class: "summary muted small" });
  const FEATURE_PAGE = 500;
  let featureLimit = FEATURE_PAGE;
  main.replaceChildren(
    el("h1", {}, "Sites along the line"),
    form,
    mapState,
    strip,
    el("h2", { class: "section" }, "Defect sites"),
    summary,
    el("div", { class: "scroll" }, table),
    el("h2", { class: "section", id: "known" }, "Known features"),
    knownSummary,
    el("div", { class: "scroll" }, knownTable),
    featureSummary,
    el("div", { class: "scroll" }, featureTable),
  );

  function siteRow(s, notes) {
    const marks = markControls(s);
    if (notes[s.site_id]) marks.querySelector(".note").value = notes[s.site_id];
    const first = s.alert_ids.length ? s.site_id : null;
    const m = s.map_site;
    const onMap = m
      ? el("div", { class: "muted small map-ref" }, `${s.side === "known" ? "on" : "map:"} ${m.kind} at ${fmtM(m.chainage_m)} (${SOURCE_TEXT[m.source] || m.source})`)
      : null;
    return el(
      "tr",
      { id: "site-" + s.site_id, "data-site": s.site_id, class: s.label && s.label.status === "repaired" && !s.reopened ? "repaired" : null },
      el(
        "td",
        { "data-h": "Position" },
        el("strong", {}, fmtM(s.odometer_m)),
        el("div", { class: "muted small" }, s.fleet, s.lat_deg !== null ? ` \u00b7 ${fmtLatLon(s.lat_deg, s.lon_deg)}` : ""),
      ),
      el("td", { "data-h": "Kind" }, kindBadge(s.kind), el("div", { class: "muted small" }, `max score ${s.max_score.toFixed(2)}`)),
      el(
        "td",
        { "data-h": "Seen by" },
        `${s.vehicles} vehicle${s.vehicles === 1 ? "" : "s"}, ${s.passes} pass${s.passes === 1 ? "" : "es"}`,
        el("div", { class: "muted small" }, `${s.alerts} alerts: ${s.vehicle_names.join(", ")}`),
      ),
      el(
        "td",
        { "data-h": "Seen" },
        fmtTime(s.first_ns),
        el("div", { class: "muted small" }, `last ${fmtTime(s.last_ns)} (${ago(s.last_ns)})`),
      ),
      el(
        "td",
        { "data-h": "State" },
        s.confirmed ? el("span", { class: "badge confirmed" }, "confirmed") : el("span", { class: "badge single" }, "1 vehicle"),
        " ",
        labelBadge(s.label && s.label.status),
        s.known_by === "map" ? [" ", el("span", { class: "badge known-map", title: "lies on a known feature of the fleet's map" }, "in the map")] : null,
        s.reopened ? [" ", el("span", { class: "badge reopened", title: "a car alarmed here after the site was marked" }, "alerted since marked")] : null,
        onMap,
        first ? el("div", { class: "small" }, el("a", { href: alertHref(first) }, "first alert \u203a")) : null,
      ),
      el("td", { "data-h": "Mark" }, marks),
    );
  }

  function mapDefectRow(m) {
    return el(
      "tr",
      { class: "map-only" },
      el("td", { "data-h": "Position" }, el("strong", {}, fmtM(m.chainage_m)), el("div", { class: "muted small" }, m.fleet, m.rail ? ` \u00b7 ${m.rail} rail` : "")),
      el("td", { "data-h": "Kind" }, kindBadge(m.kind)),
      el("td", { "data-h": "Seen by" }, "the fleet's map", el("div", { class: "muted small" }, "no stored alert here")),
      el("td", { "data-h": "Seen" }, m.last_seen_ns ? fmtTime(m.last_seen_ns) : "\u2014"),
      el("td", { "data-h": "State" }, el("span", { class: "badge map-defect" }, "map defect site")),
      el("td", { "data-h": "Mark", class: "muted small" }, "cleared by a repaired mark on its alert site, or railfbg trackmap"),
    );
  }

  function featureRow(f) {
    return el(
      "tr",
      { "data-chainage": f.chainage_m },
      el("td", { "data-h": "Chainage" }, el("strong", {}, fmtM(f.chainage_m)), el("div", { class: "muted small" }, f.fleet)),
      el("td", { "data-h": "Rail" }, f.rail || "\u2014"),
      el("td", { "data-h": "Kind" }, f.kind),
      el("td", { "data-h": "Source" }, el("span", { class: `badge source-${f.source}` }, SOURCE_TEXT[f.source] || f.source)),
      el("td", { "data-h": "Runs seen", class: "num" }, `${f.runs_seen} of ${f.runs_passed}`),
      el("td", { "data-h": "Confidence", class: "num" }, f.confidence.toFixed(2)),
      el("td", { "data-h": "Last seen" }, f.last_seen_ns ? [fmtTime(f.last_seen_ns), el("div", { class: "muted small" }, ago(f.last_seen_ns))] : el("span", { class: "muted" }, "never")),
      el(
        "td",
        { "data-h": "Alert sites" },
        f.alert_sites.length ? f.alert_sites.map((id) => el("a", { href: "#site-" + encodeURIComponent(id), class: "small" }, "site \u203a ")) : el("span", { class: "muted" }, "\u2014"),
      ),
    );
  }

  async function load() {
    let data, feats;
    try {
      const fq = apiParams(["fleet", "source"]);
      fq.set("limit", String(featureLimit));
      [data, feats] = await Promise.all([
        api("/api/sites?" + apiParams(["kind", "confirmed", "label", "fleet", "vehicle"])),
        api("/api/features?" + fq),
      ]);
    } catch (e) {
      summary.textContent = `Could not load sites: ${e.message}`;
      return;
    }
    const defects = data.sites.filter((s) => s.side !== "known");
    const known = data.sites.filter((s) => s.side === "known");
    const confirmed = defects.filter((s) => s.confirmed).length;
    const repaired = defects.filter((s) => s.label && s.label.status === "repaired").length;
    summary.textContent =
      `${defects.length} defect sites of ${data.total} alert sites, ${confirmed} confirmed by two or more vehicles` +
      (repaired ? `, ${repaired} repaired` : "") +
      (data.map_defects.length ? `; ${data.map_defects.length} more in the fleet map only` : "");
    mapState.replaceChildren(
      ...(data.maps.length
        ? data.maps.map((m) =>
            el(
              "span",
              { class: "map-line" + (m.error ? " bad" : "") },
              m.error
                ? `Fleet ${m.fleet}: the map could not be read (${m.error}).`
                : `Fleet ${m.fleet} map: version ${m.version}, updated ${ago(m.updated_ns)}, ${m.runs} runs; ${m.features} known features ` +
                    `(${m.by_source.asset} from the asset register, ${m.by_source.learned} learned, ${m.by_source.marked} marked), ${m.defects} defect sites. `,
            ),
          )
        : ["No fleet map yet: the collector has not stored one (railfbg trackmap import --db can start it from an asset register), so every alert site is listed as a defect site."]),
    );
    strip.replaceChildren(data.sites.length || feats.features.length ? lineStrip(data.sites, feats.features) : "");
    // Keep a half-typed note if the list refreshes under it.
    const notes = {};
    for (const n of main.querySelectorAll(".marks")) notes[n.dataset.site] = n.querySelector(".note").value;
    tbody.replaceChildren(...defects.map((s) => siteRow(s, notes)), ...data.map_defects.map(mapDefectRow));
    if (!defects.length && !data.map_defects.length) tbody.replaceChildren(el("tr", {}, el("td", { colspan: 6, class: "muted empty" }, "No defect sites match.")));
    knownSummary.textContent = known.length
      ? `${known.length} alert sites are known features: marked false alarm or known feature, or on a known feature of the fleet's map.`
      : "No alert site is on a known feature.";
    knownBody.replaceChildren(...known.map((s) => siteRow(s, notes)));
    knownTable.hidden = !known.length;
    const shown = feats.features.length;
    featureSummary.replaceChildren(
      feats.total
        ? `${feats.matched} of ${feats.total} known features of the fleet map${feats.matched > shown ? ` (first ${shown} shown)` : ""}.`
        : "The fleet map holds no known feature yet.",
      feats.matched > shown
        ? [" ", el("button", { type: "button", class: "more", onclick: () => { featureLimit = 10000; load(); } }, `Show all ${feats.matched}`)]
        : "",
    );
    featureBody.replaceChildren(...feats.features.map(featureRow));
    featureTable.hidden = !shown;
    if (location.hash) {
      const row = document.getElementById(decodeURIComponent(location.hash.slice(1)));
      if (row) row.classList.add("target");
    }
  }
  refresh = load;
  load();
}

// -- one alert -------------------------------------------------------------------------------

function dl(pairs) {
  return el(
    "dl",
    { class: "meta" },
    pairs.filter(([, v]) => v !== null && v !== undefined && v !== "").map(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]),
  );
}

function alertPage(key) {
  main.replaceChildren(el("p", { class: "muted" }, "loading\u2026"));
  let shown = false;
  async function load() {
    let a;
    try {
      a = await api("/api/alerts/" + keyPath(key));
    } catch (e) {
      main.replaceChildren(el("h1", {}, "Alert"), el("p", { class: "bad" }, e.message), el("p", {}, el("a", { href: "/" }, "\u2039 all alerts")));
      return;
    }
    const al = a.alert;
    const extra = Object.keys(al).filter(
      (k) => !["schema", "version", "id", "fleet", "vehicle", "side", "kind", "score", "detected_ns", "position", "speed_mps", "model_version", "threshold_version", "excerpt", "stage", "revises"].includes(k),
    );
    // The other end of a lifecycle link, with its kind and stage when the wayside has it.
    const related = (otherId, other) =>
      otherId
        ? [el("a", { href: alertHref(sameCar(a, otherId)), class: "related" }, other ? `${other.stage} ${other.kind} ${fmtTime(other.detected_ns)}` : otherId), other ? "" : el("span", { class: "muted" }, " (not received yet)")]
        : null;
    const STAGE_TEXT = { early: "early: first look at a large impact", final: "final", withdrawn: "withdrawn: not a defect after all" };
    const site = a.site;
    const siteBox = site
      ? el(
          "section",
          { class: "card" },
          el("h2", {}, "Site"),
          dl([
            ["Position", fmtM(site.odometer_m)],
            ["Lat, lon", fmtLatLon(site.lat_deg, site.lon_deg)],
            ["Seen by", `${site.vehicles} vehicles (${site.vehicle_names.join(", ")}), ${site.passes} passes, ${site.alerts} alerts`],
            ["First / last", `${fmtTime(site.first_ns)} \u2013 ${fmtTime(site.last_ns)}`],
            ["State", [site.confirmed ? el("span", { class: "badge confirmed" }, "confirmed") : el("span", { class: "badge single" }, "1 vehicle"), " ", labelBadge(site.label && site.label.status)]],
            ["Track map", siteSide(site)],
          ]),
          markControls(site),
          el("p", { class: "small" }, el("a", { href: "/sites#site-" + encodeURIComponent(site.site_id) }, "all sites \u203a")),
        )
      : null;
    const scrollY = window.scrollY;
    const oldNote = main.querySelector(".marks .note");
    const typed = oldNote ? oldNote.value : "";
    main.replaceChildren(
      el("p", { class: "small" }, el("a", { href: "/" }, "\u2039 all alerts")),
      el("h1", {}, kindBadge(a.kind), " ", ...stageBadges(a), ` ${a.vehicle} ${a.side} \u00b7 ${fmtM(a.odometer_m)}`),
      el(
        "div",
        { class: "detail" },
        el(
          "section",
          { class: "card" },
          el("h2", {}, "Alert"),
          dl([
            ["Detected", `${fmtTime(a.detected_ns)} (${ago(a.detected_ns)})`],
            ["Received", fmtTime(a.received_ns)],
            ["Fleet / vehicle", `${a.fleet} / ${a.vehicle}, ${a.side} axle box`],
            ["Kind, score", [kindBadge(a.kind), ` ${a.score.toFixed(3)}`]],
            ["Stage", STAGE_TEXT[a.stage] || a.stage],
            ["Revises", related(a.revises, a.revises_alert)],
            ["Revised by", related(a.revised_by, a.revised_by_alert)],
            ["Odometer", fmtM(a.odometer_m)],
            ["Lat, lon", fmtLatLon(a.lat_deg, a.lon_deg)],
            ["Speed", `${a.speed_mps.toFixed(1)} m/s (${(a.speed_mps * 3.6).toFixed(0)} km/h)`],
            ["Model", a.model_version],
            ["Thresholds", a.threshold_version],
            ["Excerpt", `${a.signal.n} samples at ${a.signal.fs_hz} Hz from ${fmtTime(al.excerpt.t0_ns)}`],
            ["Schema", `${al.schema} v${al.version}`],
            ["Id", el("code", {}, a.id)],
            ...extra.map((k) => [k, el("code", {}, JSON.stringify(al[k]))]),
          ]),
        ),
        siteBox,
      ),
      el("section", { class: "card wide" }, el("h2", {}, "Signal around the event"), signalPlots(a.signal)),
    );
    // A refresh (a new alert elsewhere, a mark) must not eat a half-typed note.
    const note = main.querySelector(".marks .note");
    if (note && typed) note.value = typed;
    if (shown) window.scrollTo(0, scrollY);
    shown = true;
  }
  refresh = load;
  load();
}

// -- labels ----------------------------------------------------------------------------------

function labelsPage() {
  const tbody = el("tbody", { id: "label-rows" });
  main.replaceChildren(
    el("h1", {}, "Labels"),
    el(
      "p",
      {},
      "Staff marks on sites, newest first. Export as training feedback (one row per alert of each marked site, with the site\u2019s current mark): ",
      el("a", { href: "/api/labels/export?format=csv", class: "button" }, "CSV"),
      " ",
      el("a", { href: "/api/labels/export?format=jsonl", class: "button" }, "JSON lines"),
    ),
    el(
      "div",
      { class: "scroll" },
      el("table", { class: "list labels" }, el("thead", {}, el("tr", {}, ["When (UTC)", "Mark", "Site", "By", "Note"].map((h) => el("th", {}, h)))), tbody),
    ),
  );
  async function load() {
    const data = await api("/api/labels?limit=500");
    tbody.replaceChildren(
      ...data.labels.map((l) =>
        el(
          "tr",
          {},
          el("td", { "data-h": "When" }, fmtTime(l.labelled_ns)),
          el("td", { "data-h": "Mark" }, labelBadge(l.status)),
          el("td", { "data-h": "Site" }, el("a", { href: "/sites#site-" + encodeURIComponent(l.site_id) }, fmtM(l.odometer_m)), el("span", { class: "muted" }, ` ${l.fleet}, ${l.alert_ids.length} alerts`)),
          el("td", { "data-h": "By" }, l.by || "\u2014"),
          el("td", { "data-h": "Note" }, l.note),
        ),
      ),
    );
    if (!data.labels.length) tbody.replaceChildren(el("tr", {}, el("td", { colspan: 5, class: "muted empty" }, "No site has been marked yet.")));
  }
  refresh = load;
  load();
}

// -- live updates ----------------------------------------------------------------------------

function live() {
  // One EventSource per visible tab. A browser allows only ~6 HTTP/1.1 connections per server,
  // and every open stream holds one: hidden tabs (and pages left for another) close theirs, so
  // that a few forgotten tabs cannot stall the next page load.
  const dot = document.getElementById("live");
  let polling = null;
  let es = null;
  let last = null;
  let failures = 0;
  const setDot = (text, cls) => {
    dot.textContent = text;
    dot.className = `live ${cls}`;
  };
  const startPolling = () => {
    // EventSource unavailable or refused (too many streams): fetch every 5 s instead.
    if (polling) return;
    setDot("polling", "poll");
    polling = setInterval(() => refresh(), 5000);
  };
  const stopPolling = () => {
    if (polling) clearInterval(polling);
    polling = null;
  };
  const open = () => {
    if (es || !window.EventSource) return;
    es = new EventSource("/api/events");
    es.addEventListener("open", () => {
      failures = 0;
      setDot("live", "on");
      stopPolling();
    });
    es.addEventListener("change", (ev) => {
      const v = JSON.parse(ev.data);
      const key = `${v.seq}/${v.alerts}/${v.labels}`;
      if (last !== null && key !== last) refresh();
      last = key;
    });
    es.addEventListener("error", () => {
      failures += 1;
      setDot("reconnecting", "off");
      if (failures >= 3 || (es && es.readyState === EventSource.CLOSED)) startPolling();
    });
  };
  const close = () => {
    if (es) es.close();
    es = null;
  };
  if (!window.EventSource) return startPolling();
  document.addEventListener("visibilitychange", () => {
    if (document.hidden) {
      close();
      stopPolling();
      setDot("paused", "off");
    } else {
      open();
      refresh(); // whatever arrived while hidden
    }
  });
  window.addEventListener("pagehide", close);
  window.addEventListener("pageshow", (ev) => {
    if (ev.persisted) {
      open();
      refresh();
    }
  });
  open();
}

// -- start -----------------------------------------------------------------------------------

async function start() {
  const parts = location.pathname.split("/").filter(Boolean);
  let page = "alerts";
  if (parts[0] === "alerts" && (parts.length === 2 || parts.length === 4)) {
    page = "alert";
    alertPage(parts.slice(1).map(decodeURIComponent).join("/"));
  } else if (parts[0] === "sites") {
    page = "sites";
    sitesPage();
  } else if (parts[0] === "labels") {
    page = "labels";
    labelsPage();
  } else {
    alertsPage();
  }
  document.body.dataset.page = page;
  for (const a of document.querySelectorAll("nav a")) {
    if (a.dataset.nav === page || (page === "alert" && a.dataset.nav === "alerts")) a.setAttribute("aria-current", "page");
  }
  try {
    health = await api("/api/health");
  } catch (e) {
    health = null;
  }
  updateSignin();
  live();
}

// Redraw at the new width once a resize (or a phone's rotation) has settled.
let resizeTimer = null;
let lastWidth = window.innerWidth;
window.addEventListener("resize", () => {
  if (window.innerWidth === lastWidth) return;
  lastWidth = window.innerWidth;
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(() => refresh(), 250);
});

start();
