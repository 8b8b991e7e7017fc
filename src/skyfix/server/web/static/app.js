/* skyfix server page: nodes, surveys and runs, crop labelling. Plain JS, SVG and Canvas;
   nothing is loaded from outside the server. JSON endpoints: docs/web.md. */
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const TRACK_COLOURS = ["#1565c0", "#2e7d32", "#6a1b9a", "#00838f", "#ad1457", "#4e342e",
  "#283593", "#558b2f"];
const state = { token: localStorage.getItem("skyfix.token") || "", info: null, who: null,
  runs: [], run: null, nodesTimer: null,
  label: { run: null, crops: [], offset: 0, limit: 48, cursor: 0, undo: [], session: 0,
           busy: false, total: 0, matching: 0 } };

const $ = (sel) => document.querySelector(sel);

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of kids) if (c !== null && c !== undefined)
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function svg(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) if (v !== null && v !== undefined)
    e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function message(text, isError) {
  const m = $("#message");
  if (!text) { m.hidden = true; return; }
  m.textContent = text;
  m.className = isError ? "error" : "";
  m.hidden = false;
}

class ApiError extends Error {
  constructor(status, detail, body) { super(detail); this.status = status; this.body = body; }
}

async function api(path, opts) {
  opts = opts || {};
  const headers = Object.assign({}, opts.headers || {});
  if (state.token) headers["Authorization"] = "Bearer " + state.token;
  if (opts.json !== undefined) {
    headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(opts.json);
  }
  const r = await fetch(path, { method: opts.method || "GET", headers, body: opts.body });
  let body = null;
  const ct = r.headers.get("content-type") || "";
  if (ct.includes("json")) body = await r.json();
  if (!r.ok) {
    let detail = (body && body.detail) || r.statusText;
    if (r.status === 401) detail = (state.token ? "token refused: " : "this needs a token: ")
      + detail;
    throw new ApiError(r.status, detail, body);
  }
  return body;
}

function showError(err) {
  message(err instanceof ApiError ? `${err.status}: ${err.message}` : String(err), true);
}

/* ---------- formatting ---------- */
function iso(t) {
  if (t === null || t === undefined) return "-";
  return new Date(Math.round(t) * 1000).toISOString().slice(0, 19).replace("T", " ") + "Z";
}
function age(s) {
  if (s === null || s === undefined) return "never";
  const a = Math.abs(s);
  const txt = a < 90 ? `${a.toFixed(0)} s` : a < 5400 ? `${(a / 60).toFixed(0)} min`
    : a < 172800 ? `${(a / 3600).toFixed(1)} h` : `${(a / 86400).toFixed(1)} d`;
  return s < 0 ? `in ${txt}` : `${txt} ago`;
}
function bytes(b) {
  if (b === null || b === undefined) return "-";
  const u = ["B", "kB", "MB", "GB", "TB"];
  let i = 0;
  while (b >= 1000 && i < u.length - 1) { b /= 1000; i++; }
  return `${b.toFixed(i ? 1 : 0)} ${u[i]}`;
}
function num(x, nd, unit) {
  return x === null || x === undefined ? "-" : `${Number(x).toFixed(nd)}${unit || ""}`;
}

/* ---------- token ---------- */
async function checkToken() {
  const who = $("#who");
  state.who = null;
  if (!state.token) {
    who.textContent = state.info && state.info.public_read ? "no token: read-only (public read)"
      : "no token";
    return;
  }
  try {
    state.who = await api("/api/v1/whoami");
    who.textContent = `${state.who.role} ${state.who.label || state.who.site || ""}`.trim();
  } catch (e) {
    who.textContent = "token refused";
    showError(e);
  }
}

function setupToken() {
  $("#token").value = state.token;
  $("#token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    state.token = $("#token").value.trim();
    localStorage.setItem("skyfix.token", state.token);
    message("");
    checkToken().then(route);
  });
  $("#token-clear").addEventListener("click", () => {
    state.token = "";
    $("#token").value = "";
    localStorage.removeItem("skyfix.token");
    checkToken().then(route);
  });
}

/* ---------- nodes ---------- */
function timeline(site, t0, t1) {
  const W = 240, H = 16;
  const s = svg("svg", { width: W, height: H, class: "timeline",
                         "data-gaps": site.gaps.length, "data-site": site.site });
  const x = (t) => Math.max(0, Math.min(W, (t - t0) / (t1 - t0) * W));
  // red background, then the covered stretches between the gaps (at least 1 px: a short
  // segment stays visible over 24 h)
  const bg = svg("rect", { x: 0, y: 0, width: W, height: H, class: "gap" }, s);
  svg("title", {}, bg).textContent = `${site.gaps.length} gap(s) in the window`;
  const gaps = [...site.gaps].sort((a, b) => a.t_start_unix_s - b.t_start_unix_s);
  let from = t0;
  for (const g of gaps.concat([{ t_start_unix_s: t1, t_end_unix_s: t1 }])) {
    if (g.t_start_unix_s > from) {
      const r = svg("rect", { x: x(from), y: 0, width: Math.max(1, x(g.t_start_unix_s) - x(from)),
                              height: H, class: "cov" }, s);
      svg("title", {}, r).textContent = `video ${iso(from)} .. ${iso(g.t_start_unix_s)}`;
    }
    from = Math.max(from, g.t_end_unix_s);
  }
  for (let k = 1; k < 4; k++) svg("line", { x1: W * k / 4, x2: W * k / 4, y1: 0, y2: H,
                                             class: "tick" }, s);
  return s;
}

async function loadNodes() {
  try {
    const d = await api("/api/v1/nodes?hours=24");
    message("");
    const tb = $("#node-table tbody");
    tb.replaceChildren();
    $("#nodes-empty").hidden = d.sites.length > 0;
    $("#nodes-updated").textContent = `updated ${iso(d.t_unix_s)}`;
    for (const s of d.sites) {
      const sync = s.clock_synchronized === true ? el("span", { class: "badge ok", text: "synced" })
        : s.clock_synchronized === false ? el("span", { class: "badge bad", text: "NOT synced" })
        : el("span", { class: "badge warn", text: "unknown" });
      const syncTxt = [s.clock_source, s.clock_stratum !== null ? `stratum ${s.clock_stratum}` : null]
        .filter(Boolean).join(", ");
      const tempCls = s.cpu_temperature_c !== null && s.cpu_temperature_c >= 75 ? "badge bad" : "";
      const diskCls = s.disk_free_fraction !== null && s.disk_free_fraction < 0.1 ? "badge bad" : "";
      const stateBadge = s.stale
        ? el("span", { class: "badge stale", text: "STALE",
                       title: `no heartbeat for ${age(s.heartbeat_age_s)}` })
        : el("span", { class: "badge ok", text: s.recording === false ? "idle" : "OK" });
      const sub = (text) => el("div", { class: "muted small", text });
      const row = el("tr", { class: "node" + (s.stale ? " stale" : ""), "data-site": s.site,
                             "data-stale": String(s.stale) },
        el("td", { class: "site", text: s.site }),
        el("td", {}, stateBadge, sub(`heartbeat ${age(s.heartbeat_age_s)}`)),
        el("td", {}, timeline(s, d.window_start_unix_s, d.window_end_unix_s)),
        el("td", { class: "coverage" }, s.coverage_fraction === null ? "-"
          : `${(100 * s.coverage_fraction).toFixed(1)} %`, sub(`${s.gaps.length} gap(s)`)),
        el("td", { title: s.last_segment || "" }, iso(s.last_segment_end_unix_s),
           sub(age(s.last_segment_age_s))),
        el("td", { class: "queue", text: s.queue_length === null ? "-"
          : `${s.queue_length}` + (s.queue_bytes ? ` (${bytes(s.queue_bytes)})` : "") }),
        el("td", { class: "offset", text: s.clock_offset_s === null ? "-"
          : `${(s.clock_offset_s * 1000).toFixed(1)} ms` }),
        el("td", {}, sync, sub(syncTxt || "\u00a0")),
        el("td", {}, el("span", { class: diskCls, text: s.disk_free_bytes === null ? "-"
          : bytes(s.disk_free_bytes) }), sub(s.disk_free_fraction !== null
            ? `${(100 * s.disk_free_fraction).toFixed(0)} % free` : "\u00a0")),
        el("td", {}, el("span", { class: tempCls, text: num(s.cpu_temperature_c, 1, " °C") })));
      if (s.last_error) row.title = "last error: " + s.last_error;
      tb.append(row);
    }
  } catch (e) { showError(e); }
}

/* ---------- surveys and runs ---------- */
async function loadRunsList() {
  const [sv, rv] = await Promise.all([api("/api/v1/surveys"), api("/api/v1/runs")]);
  const stb = $("#survey-table tbody");
  stb.replaceChildren();
  $("#surveys-empty").hidden = sv.surveys.length > 0;
  for (const s of sv.surveys) {
    stb.append(el("tr", { class: "survey-row" }, el("td", { text: s.title || s.name }),
      el("td", { text: (s.sites || []).join(", ") || s.error || "-" }),
      el("td", { text: s.videos ?? "-" }), el("td", { text: iso(s.t_start_unix_s) }),
      el("td", { text: iso(s.t_end_unix_s) }), el("td", { class: "muted", text: s.path })));
  }
  state.runs = rv.runs;
  const rtb = $("#run-table tbody");
  rtb.replaceChildren();
  $("#runs-empty").hidden = rv.runs.length > 0;
  for (const r of rv.runs) {
    const c = r.compare;
    rtb.append(el("tr", { class: "run-row", "data-run": r.name },
      el("td", {}, el("a", { href: `#runs/${r.name}`, text: r.name })),
      el("td", { text: r.n_tracks ?? "-" }), el("td", { text: r.n_points ?? "-" }),
      el("td", { text: iso(r.t_start_unix_s) }), el("td", { text: iso(r.t_end_unix_s) }),
      el("td", { text: num(r.sigma_median_m, 1, " m") }),
      el("td", { text: c ? `${c.icao || ""} RMS ${num(c.vertical_profile_rms_m, 2)} / ${num(c.horizontal_plane_rms_m, 2)} m` : "-" }),
      el("td", {}, el("a", { href: `#label/${r.name}`, text: "label crops" }))));
  }
}

async function downloadLink(ev) {
  if (!state.token) return;               // public read: the plain link works
  ev.preventDefault();
  const a = ev.currentTarget;
  try {
    const r = await fetch(a.href, { headers: { Authorization: "Bearer " + state.token } });
    if (!r.ok) throw new ApiError(r.status, (await r.json()).detail);
    const url = URL.createObjectURL(await r.blob());
    const tmp = el("a", { href: url });
    if (a.dataset.file === "report.html") tmp.target = "_blank";
    else tmp.download = a.dataset.file;
    document.body.append(tmp);
    tmp.click();
    tmp.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
  } catch (e) { showError(e); }
}

async function loadRun(name) {
  for (const tr of document.querySelectorAll("tr.run-row"))
    tr.classList.toggle("selected", tr.dataset.run === name);
  const v = await api(`/api/v1/runs/${encodeURIComponent(name)}`);
  state.run = v;
  $("#run-detail").hidden = false;
  $("#run-title").textContent = `Run ${v.name}: ${v.tracks.length} track(s), ${v.n_points} point(s)`;
  const dl = $("#run-downloads");
  dl.replaceChildren();
  for (const f of v.files) {
    const a = el("a", { class: "dl", href: `/api/v1/runs/${encodeURIComponent(name)}/files/${f}`,
                        "data-file": f, text: f, onclick: downloadLink });
    if (f === "report.html") a.target = "_blank";
    else a.setAttribute("download", f);
    dl.append(a);
  }
  const notes = [...(v.notes || [])];
  if (v.frame) notes.push(`frame: ${v.frame.label}, x axis heading ${v.frame.heading_deg.toFixed(1)}°`);
  if (v.sigma_kind) notes.push(`sigma: ${v.sigma_kind}`);
  if (v.adsb) notes.push(`${v.adsb.label}: ${v.adsb.n} points (${v.adsb.source})`);
  $("#run-notes").textContent = notes.join(" · ");
  const ct = $("#run-compare");
  ct.replaceChildren();
  ct.hidden = !v.compare;
  if (v.compare) {
    const rows = [["aircraft", `${v.compare.icao || ""} ${v.compare.callsign || ""}`],
      ["matched ADS-B points", v.compare.n_matched],
      ["time offset ADS-B minus camera", `${num(v.compare.offset_s, 3, " s")} ± ${num(v.compare.offset_sigma_s, 3, " s")}`],
      ["RMS vertical profile (paper Fig. 14a)", num(v.compare.vertical_profile_rms_m, 2, " m")],
      ["RMS horizontal plane (paper Fig. 14b)", num(v.compare.horizontal_plane_rms_m, 2, " m")],
      ["RMS 3D time-matched", num(v.compare.rms_3d_m, 2, " m")]];
    for (const [k, val] of rows) ct.append(el("tr", {}, el("th", { text: k }), el("td", { text: val ?? "-" })));
  }
  drawVertical(v);
  drawHorizontal(v);
  view3d.set(v);
}

/* ---------- 2D plots (SVG) ---------- */
function niceTicks(lo, hi, n) {
  const span = hi - lo || 1;
  const step0 = span / (n || 5);
  const mag = Math.pow(10, Math.floor(Math.log10(step0)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0);
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9 * span; t += step) out.push(+t.toFixed(10));
  return out;
}

function extent(arrs, pad) {
  let lo = Infinity, hi = -Infinity;
  for (const a of arrs) for (const v of a) if (v !== null && isFinite(v)) {
    if (v < lo) lo = v; if (v > hi) hi = v;
  }
  if (!isFinite(lo)) { lo = 0; hi = 1; }
  if (hi - lo < 1e-6) { lo -= 1; hi += 1; }
  const p = (hi - lo) * (pad || 0.05);
  return [lo - p, hi + p];
}

function plotFrame(el_, xr, yr, xlabel, ylabel, equal) {
  el_.replaceChildren();
  const W = +el_.getAttribute("width"), H = +el_.getAttribute("height");
  const m = { l: 58, r: 12, t: 10, b: 38 };
  const pw = W - m.l - m.r, ph = H - m.t - m.b;
  if (equal) {           // same metres per pixel on both axes
    const s = Math.max((xr[1] - xr[0]) / pw, (yr[1] - yr[0]) / ph);
    const cx = (xr[0] + xr[1]) / 2, cy = (yr[0] + yr[1]) / 2;
    xr = [cx - s * pw / 2, cx + s * pw / 2];
    yr = [cy - s * ph / 2, cy + s * ph / 2];
  }
  const X = (v) => m.l + (v - xr[0]) / (xr[1] - xr[0]) * pw;
  const Y = (v) => m.t + ph - (v - yr[0]) / (yr[1] - yr[0]) * ph;
  const ax = svg("g", { class: "axis" }, el_);
  for (const t of niceTicks(xr[0], xr[1], 6)) {
    svg("line", { x1: X(t), x2: X(t), y1: m.t, y2: m.t + ph, class: "gridline" }, ax);
    svg("text", { x: X(t), y: m.t + ph + 14, "text-anchor": "middle" }, ax).textContent = t;
  }
  for (const t of niceTicks(yr[0], yr[1], 5)) {
    svg("line", { x1: m.l, x2: m.l + pw, y1: Y(t), y2: Y(t), class: "gridline" }, ax);
    svg("text", { x: m.l - 4, y: Y(t) + 4, "text-anchor": "end" }, ax).textContent = t;
  }
  svg("rect", { x: m.l, y: m.t, width: pw, height: ph, fill: "none", stroke: "#889" }, ax);
  svg("text", { x: m.l + pw / 2, y: H - 6, "text-anchor": "middle", class: "lab" }, el_)
    .textContent = xlabel;
  svg("text", { x: 12, y: m.t + ph / 2, "text-anchor": "middle", class: "lab",
                transform: `rotate(-90 12 ${m.t + ph / 2})` }, el_).textContent = ylabel;
  const clip = "clip-" + el_.id;
  const defs = svg("defs", {}, el_);
  svg("rect", { x: m.l, y: m.t, width: pw, height: ph }, svg("clipPath", { id: clip }, defs));
  const g = svg("g", { "clip-path": `url(#${clip})` }, el_);
  return { X, Y, g, m, pw, ph, xr, yr };
}

function drawPoints(P, xs, ys, colour, cls) {
  let n = 0;
  for (let i = 0; i < xs.length; i++) {
    if (xs[i] === null || ys[i] === null) continue;
    svg("circle", { cx: P.X(xs[i]).toFixed(1), cy: P.Y(ys[i]).toFixed(1), r: 2.2, fill: colour,
                    class: cls }, P.g);
    n++;
  }
  return n;
}

function drawAdsb(P, xs, ys) {
  const d = xs.map((x, i) => `${i ? "L" : "M"}${P.X(x).toFixed(1)},${P.Y(ys[i]).toFixed(1)}`).join("");
  svg("path", { d, class: "adsb" }, P.g);
  for (let i = 0; i < xs.length; i++)
    svg("rect", { x: P.X(xs[i]) - 2, y: P.Y(ys[i]) - 2, width: 4, height: 4, class: "adsb-pt" }, P.g);
}

function legend(el_, items) {
  const W = +el_.getAttribute("width");
  let y = 18;
  for (const [label, colour] of items) {
    svg("rect", { x: W - 150, y: y - 8, width: 9, height: 9, fill: colour }, el_);
    svg("text", { x: W - 136, y, class: "lab" }, el_).textContent = label;
    y += 14;
  }
}

function drawVertical(v) {
  const s = $("#view-vertical");
  const xa = v.tracks.map((t) => t.x_m).concat(v.adsb ? [v.adsb.x_m] : []);
  const za = v.tracks.map((t) => t.z_m.map((z, i) => z + (t.sigma_v_m[i] || 0)))
    .concat(v.tracks.map((t) => t.z_m.map((z, i) => z - (t.sigma_v_m[i] || 0))))
    .concat(v.adsb ? [v.adsb.z_m] : []).concat([v.sites.map((x) => x.z_m)]);
  const xr = extent(xa.length ? xa : [[0, 1]]);
  const zr = extent(za);
  const xl = v.frame && v.frame.kind === "runway" ? "x along the runway frame (m)"
    : "distance along track (m)";
  const P = plotFrame(s, xr, zr, xl, "height (m)", false);
  for (const st of v.sites) {
    svg("line", { x1: P.X(st.x_m), x2: P.X(st.x_m), y1: P.m.t, y2: P.m.t + P.ph,
                  class: "site-line" }, P.g);
    svg("text", { x: P.X(st.x_m) + 3, y: P.m.t + 12, class: "lab" }, P.g).textContent = st.name;
  }
  if (v.adsb) drawAdsb(P, v.adsb.x_m, v.adsb.z_m);
  let n = 0;
  v.tracks.forEach((t, k) => {
    const c = TRACK_COLOURS[k % TRACK_COLOURS.length];
    for (let i = 0; i < t.n; i++) {
      const sg = t.sigma_v_m[i];
      if (sg === null || t.x_m[i] === null) continue;
      svg("line", { x1: P.X(t.x_m[i]).toFixed(1), x2: P.X(t.x_m[i]).toFixed(1),
                    y1: P.Y(t.z_m[i] - sg).toFixed(1), y2: P.Y(t.z_m[i] + sg).toFixed(1),
                    stroke: c, class: "err" }, P.g);
    }
    n += drawPoints(P, t.x_m, t.z_m, c, "pt cam");
  });
  s.dataset.nPoints = n;
  legend(s, v.tracks.slice(0, 6).map((t, k) => [`track ${t.track_id}`, TRACK_COLOURS[k % 8]])
    .concat(v.adsb ? [["ADS-B", "#e07b00"]] : []));
}

function drawHorizontal(v) {
  const s = $("#view-horizontal");
  const rw = v.frame && v.frame.kind === "runway";
  const kx = rw ? "x_m" : "east_m", ky = rw ? "y_m" : "north_m";
  const xa = v.tracks.map((t) => t[kx]).concat(v.adsb ? [v.adsb[kx]] : [])
    .concat([v.sites.map((x) => x[kx])]);
  const ya = v.tracks.map((t) => t[ky]).concat(v.adsb ? [v.adsb[ky]] : [])
    .concat([v.sites.map((x) => x[ky])]);
  // the cross-track scale may be stretched (up to 8x) so that lateral errors show; the
  // sigma discs are drawn as ellipses in that scale
  const xr = extent(xa, 0.08);
  let yr = extent(ya, 0.08);
  const Wp = +s.getAttribute("width") - 70, Hp = +s.getAttribute("height") - 48;
  const minY = (xr[1] - xr[0]) * Hp / Wp / 8;
  if (yr[1] - yr[0] < minY) {
    const c = (yr[0] + yr[1]) / 2;
    yr = [c - minY / 2, c + minY / 2];
  }
  const P = plotFrame(s, xr, yr, rw ? "x runway frame (m)" : "east (m)",
                      rw ? "y runway frame, left (m)" : "north (m)", false);
  const mppx = (P.xr[1] - P.xr[0]) / P.pw, mppy = (P.yr[1] - P.yr[0]) / P.ph;
  if (v.adsb) drawAdsb(P, v.adsb[kx], v.adsb[ky]);
  let n = 0;
  v.tracks.forEach((t, k) => {
    const c = TRACK_COLOURS[k % TRACK_COLOURS.length];
    for (let i = 0; i < t.n; i++) {
      const sg = t.sigma_h_m[i];
      if (sg === null || t[kx][i] === null) continue;
      svg("ellipse", { cx: P.X(t[kx][i]).toFixed(1), cy: P.Y(t[ky][i]).toFixed(1),
                       rx: Math.max(0.5, sg / mppx).toFixed(1), ry: Math.max(0.5, sg / mppy).toFixed(1),
                       fill: c, class: "sig" }, P.g);
    }
    n += drawPoints(P, t[kx], t[ky], c, "pt cam");
  });
  for (const st of v.sites) {
    const x = P.X(st[kx]), y = P.Y(st[ky]);
    svg("path", { d: `M${x},${y - 7}L${x - 6},${y + 5}L${x + 6},${y + 5}Z`, class: "site" }, P.g);
    svg("text", { x: x + 8, y: y + 4, class: "lab" }, P.g).textContent = st.name;
  }
  s.dataset.nPoints = n;
}

/* ---------- 3D (Canvas, orthographic, drag to rotate) ---------- */
const view3d = {
  v: null, yaw: -0.6, pitch: 0.45, zoom: 1,
  init() {
    const c = $("#view-3d");
    let drag = null;
    c.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; c.style.cursor = "grabbing"; });
    window.addEventListener("mouseup", () => { drag = null; c.style.cursor = "grab"; });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      this.yaw += (e.clientX - drag[0]) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY];
      this.redraw();
    });
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoom *= e.deltaY < 0 ? 1.15 : 1 / 1.15;
      this.redraw();
    }, { passive: false });
  },
  set(v) { this.v = v; this.zoom = 1; this.draw(); },
  redraw() {                                  // at most once per animation frame
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  },
  draw() {
    const c = $("#view-3d"), ctx = c.getContext("2d"), v = this.v;
    ctx.clearRect(0, 0, c.width, c.height);
    if (!v) return;
    const pts = [];
    v.tracks.forEach((t) => { for (let i = 0; i < t.n; i++) pts.push([t.east_m[i], t.north_m[i], t.up_m[i]]); });
    v.sites.forEach((s) => pts.push([s.east_m, s.north_m, s.up_m]));
    if (v.adsb) for (let i = 0; i < v.adsb.n; i++) pts.push([v.adsb.east_m[i], v.adsb.north_m[i], v.adsb.up_m[i]]);
    if (!pts.length) { c.dataset.nPoints = 0; return; }
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (const p of pts) for (let k = 0; k < 3; k++) {
      if (p[k] < lo[k]) lo[k] = p[k];
      if (p[k] > hi[k]) hi[k] = p[k];
    }
    const ctr = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
    const R = Math.max(1, ...[0, 1, 2].map((k) => hi[k] - lo[k])) / 2;
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const scale = Math.min(c.width, c.height) / (2.3 * R) * this.zoom;
    const proj = (p) => {
      const x = p[0] - ctr[0], y = p[1] - ctr[1], z = p[2] - ctr[2];
      const xr = cy * x - sy * y, yr = sy * x + cy * y;          // yaw about up
      const depth = cp * yr + sp * z, up = -sp * yr + cp * z;    // pitch
      return [c.width / 2 + xr * scale, c.height / 2 - up * scale, depth];
    };
    // ground grid at the lowest site / point height
    const zg = Math.min(lo[2], ...v.sites.map((s) => s.up_m));
    ctx.strokeStyle = "#dde2ea"; ctx.lineWidth = 1;
    const step = niceTicks(0, 2 * R, 6)[1] || R;
    for (let g = Math.floor((ctr[0] - R) / step) * step; g <= ctr[0] + R; g += step) {
      const a = proj([g, ctr[1] - R, zg]), b = proj([g, ctr[1] + R, zg]);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    for (let g = Math.floor((ctr[1] - R) / step) * step; g <= ctr[1] + R; g += step) {
      const a = proj([ctr[0] - R, g, zg]), b = proj([ctr[0] + R, g, zg]);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    // axes: east, north, up
    const o = [ctr[0] - R, ctr[1] - R, zg];
    ctx.font = "12px sans-serif";
    for (const [d, lab, col] of [[[R, 0, 0], "E", "#c62828"], [[0, R, 0], "N", "#2e7d32"], [[0, 0, R], "U", "#1565c0"]]) {
      const a = proj(o), b = proj([o[0] + d[0] * 0.6, o[1] + d[1] * 0.6, o[2] + d[2] * 0.6]);
      ctx.strokeStyle = col; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      ctx.fillStyle = col; ctx.fillText(lab, b[0] + 3, b[1] - 3);
    }
    // sites: a vertical stem from the ground and a triangle
    ctx.fillStyle = "#111"; ctx.strokeStyle = "#111"; ctx.lineWidth = 1;
    for (const s of v.sites) {
      const a = proj([s.east_m, s.north_m, zg]), b = proj([s.east_m, s.north_m, s.up_m]);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(b[0], b[1] - 7); ctx.lineTo(b[0] - 6, b[1] + 5); ctx.lineTo(b[0] + 6, b[1] + 5); ctx.fill();
      ctx.fillText(s.name, b[0] + 8, b[1] + 4);
    }
    // camera points, far ones first, with their ground shadow
    // one path per track (fast with tens of thousands of points)
    let nCam = 0;
    ctx.fillStyle = "rgba(80,90,110,0.18)";
    ctx.beginPath();
    for (const t of v.tracks) for (let i = 0; i < t.n; i++) {
      const s = proj([t.east_m[i], t.north_m[i], zg]);
      ctx.rect(s[0] - 1, s[1] - 1, 2, 2);
    }
    ctx.fill();
    v.tracks.forEach((t, k) => {
      ctx.fillStyle = TRACK_COLOURS[k % TRACK_COLOURS.length];
      ctx.beginPath();
      for (let i = 0; i < t.n; i++) {
        const p = proj([t.east_m[i], t.north_m[i], t.up_m[i]]);
        ctx.moveTo(p[0] + 2.4, p[1]);
        ctx.arc(p[0], p[1], 2.4, 0, 2 * Math.PI);
      }
      ctx.fill();
      nCam += t.n;
    });
    const cam = { length: nCam };
    if (v.adsb) {                             // on top: it often runs right over the points
      ctx.strokeStyle = "#e07b00"; ctx.fillStyle = "#e07b00"; ctx.lineWidth = 1.2; ctx.beginPath();
      for (let i = 0; i < v.adsb.n; i++) {
        const p = proj([v.adsb.east_m[i], v.adsb.north_m[i], v.adsb.up_m[i]]);
        if (i) ctx.lineTo(p[0], p[1]); else ctx.moveTo(p[0], p[1]);
      }
      ctx.stroke();
      for (let i = 0; i < v.adsb.n; i++) {
        const p = proj([v.adsb.east_m[i], v.adsb.north_m[i], v.adsb.up_m[i]]);
        ctx.fillRect(p[0] - 2, p[1] - 2, 4, 4);
      }
    }
    c.dataset.nPoints = cam.length;
    $("#legend-3d").textContent = `${cam.length} camera points` + (v.adsb ? `, ADS-B in orange` : "");
  },
};

/* ---------- labelling ---------- */
function progressText() {
  const L = state.label, p = $("#label-progress");
  const c = L.counts || { aircraft: 0, other: 0 };
  const labelled = (c.aircraft || 0) + (c.other || 0);
  p.dataset.labelled = labelled;
  p.dataset.total = L.total;
  p.textContent = `labelled ${labelled} of ${L.total} (aircraft ${c.aircraft || 0}, other ${c.other || 0})`;
  $("#label-session").textContent = `this session: ${L.session}`;
}

async function loadLabelRuns(selected) {
  state.runs = (await api("/api/v1/runs")).runs;
  const sel = $("#label-run");
  sel.replaceChildren(...state.runs.map((r) => el("option", { value: r.name, text: r.name })));
  const name = selected || state.label.run || (state.runs[0] && state.runs[0].name);
  if (name) sel.value = name;
  return name;
}

async function loadCrops(keepCursor) {
  const L = state.label;
  if (!L.run) { $("#label-empty").hidden = false; return; }
  const unl = $("#label-unlabelled").checked;
  const d = await api(`/api/v1/runs/${encodeURIComponent(L.run)}/crops?offset=${L.offset}` +
                      `&limit=${L.limit}&unlabelled=${unl}&images=true`);
  L.crops = d.crops; L.total = d.total; L.matching = d.matching; L.counts = d.counts;
  if (!keepCursor) L.cursor = 0;
  L.cursor = Math.min(L.cursor, Math.max(0, L.crops.length - 1));
  const grid = $("#crop-grid");
  grid.replaceChildren();
  $("#label-empty").hidden = L.crops.length > 0;
  L.crops.forEach((c, i) => {
    const hint = c.class ? `${c.class} ${c.confidence !== null ? c.confidence.toFixed(2) : ""}` : "";
    const tile = el("div", { class: "crop", "data-crop-id": c.crop_id, "data-index": i,
                             "data-label": c.label || "",
                             onclick: () => { L.cursor = i; highlight(); } },
      el("img", { src: "data:image/png;base64," + c.png_b64, alt: c.crop_id }),
      el("div", { class: "lab", text: c.label || "\u00a0" }),
      el("div", { class: "muted", text: c.site ? `${c.site} #${c.det_id}` : c.crop_id }),
      el("div", { class: "muted", text: [c.track_id !== null && c.track_id >= 0 ? `track ${c.track_id}` : null,
        c.elevation_deg !== null ? `el ${c.elevation_deg.toFixed(0)}°` : null].filter(Boolean).join(" ") }),
      el("div", { class: "muted", text: hint ? `model: ${hint}` : "\u00a0" }));
    grid.append(tile);
  });
  progressText();
  highlight();
}

function highlight() {
  const L = state.label;
  document.querySelectorAll(".crop").forEach((t, i) => t.classList.toggle("current", i === L.cursor));
  const cur = document.querySelector(".crop.current");
  if (cur && cur.scrollIntoView) cur.scrollIntoView({ block: "nearest" });
}

function tileOf(cropId) { return document.querySelector(`.crop[data-crop-id="${cropId}"]`); }

function applyLabel(crop, label, rev) {
  crop.label = label; crop.rev = rev;
  const t = tileOf(crop.crop_id);
  if (t) { t.dataset.label = label || ""; t.querySelector(".lab").textContent = label || "\u00a0"; }
}

async function labelCurrent(label) {
  const L = state.label;
  const crop = L.crops[L.cursor];
  if (!crop || L.busy) return;
  if (!state.token) { message("labelling needs a token: paste one above (skyfix server tokens add)", true); return; }
  L.busy = true;
  try {
    const prev = { label: crop.label, rev: crop.rev };
    const r = await api(`/api/v1/runs/${encodeURIComponent(L.run)}/labels/${encodeURIComponent(crop.crop_id)}`,
                        { method: "PUT", json: { label } });
    L.undo.push({ crop, prevLabel: prev.label, rev: r.rev });
    applyLabel(crop, label, r.rev);
    L.counts = r.counts; L.session++;
    progressText();
    message("");
    await advance();
  } catch (e) { showError(e); } finally { L.busy = false; }
}

async function advance() {
  const L = state.label;
  const unl = $("#label-unlabelled").checked;
  let i = L.cursor + 1;
  while (i < L.crops.length && unl && L.crops[i].label) i++;
  if (i < L.crops.length) { L.cursor = i; highlight(); return; }
  // page done: the next one (with "only unlabelled" the labelled ones drop out)
  if (unl && L.matching > L.crops.length) await loadCrops(false);
  else if (!unl && L.offset + L.limit < L.matching) { L.offset += L.limit; await loadCrops(false); }
  else { L.cursor = L.crops.length - 1; highlight(); message("end of the crops of this run"); }
}

async function undo() {
  const L = state.label;
  if (L.busy || !L.undo.length) return;
  const u = L.undo.pop();
  L.busy = true;
  const base = `/api/v1/runs/${encodeURIComponent(L.run)}/labels/${encodeURIComponent(u.crop.crop_id)}`;
  try {
    let r;
    if (u.prevLabel) {
      r = await api(base, { method: "PUT", json: { label: u.prevLabel, if_rev: u.rev } });
      applyLabel(u.crop, u.prevLabel, r.rev);
    } else {
      r = await api(`${base}?if_rev=${u.rev}`, { method: "DELETE" });
      applyLabel(u.crop, null, 0);
    }
    L.counts = r.counts; L.session = Math.max(0, L.session - 1);
    progressText();
    let idx = L.crops.indexOf(u.crop);
    if (idx < 0) {                            // it was on an earlier page: show that again
      await loadCrops(false);
      idx = L.crops.findIndex((c) => c.crop_id === u.crop.crop_id);
    }
    if (idx >= 0) { L.cursor = idx; highlight(); }
    message(`undone: ${u.crop.crop_id}`);
  } catch (e) {
    showError(e);
  } finally { L.busy = false; }
}

function onKey(ev) {
  if (!$("#view-label") || $("#view-label").hidden) return;
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
  if (ev.ctrlKey || ev.metaKey || ev.altKey) {
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "z") { ev.preventDefault(); enqueue(undo); }
    return;
  }
  const L = state.label;
  const k = ev.key;
  let act = null;
  if (k === "a" || k === "1") act = () => labelCurrent("aircraft");
  else if (k === "o" || k === "2") act = () => labelCurrent("other");
  else if (k === "u" || k === "Backspace") act = undo;
  else if (k === "ArrowRight" || k === "l" || k === " ")
    act = () => { L.cursor = Math.min(L.crops.length - 1, L.cursor + 1); highlight(); };
  else if (k === "ArrowLeft" || k === "h")
    act = () => { L.cursor = Math.max(0, L.cursor - 1); highlight(); };
  else if (k === "n")
    act = () => { if (L.offset + L.limit < L.matching) { L.offset += L.limit; return loadCrops(false); } };
  else if (k === "p")
    act = () => { L.offset = Math.max(0, L.offset - L.limit); return loadCrops(false); };
  if (!act) return;
  ev.preventDefault();
  enqueue(act);
}

// keys act in the order pressed, each after the previous one's request has answered: a
// fast labeller loses no keystroke and the cursor never races ahead of the server
function enqueue(act) {
  const L = state.label;
  L.queue = (L.queue || Promise.resolve()).then(act).catch(showError);
}

/* ---------- routing ---------- */
async function route() {
  const h = (location.hash || "#nodes").slice(1);
  const [view, arg] = h.split("/");
  const v = ["nodes", "runs", "label"].includes(view) ? view : "nodes";
  for (const n of ["nodes", "runs", "label"]) {
    $(`#view-${n}`).hidden = n !== v;
    $(`#nav-${n}`).classList.toggle("active", n === v);
  }
  clearInterval(state.nodesTimer);
  try {
    if (v === "nodes") {
      await loadNodes();
      state.nodesTimer = setInterval(loadNodes, 30000);
    } else if (v === "runs") {
      await loadRunsList();
      if (arg) await loadRun(decodeURIComponent(arg));
      else $("#run-detail").hidden = true;
    } else {
      const name = await loadLabelRuns(arg ? decodeURIComponent(arg) : null);
      if (name !== state.label.run) {
        state.label.run = name; state.label.offset = 0; state.label.undo = [];
      }
      await loadCrops(false);
    }
    document.body.dataset.view = v;
    document.body.dataset.ready = "1";
  } catch (e) {
    document.body.dataset.ready = "1";
    showError(e);
  }
}

async function main() {
  setupToken();
  view3d.init();
  $("#label-run").addEventListener("change", (e) => { location.hash = `#label/${e.target.value}`; });
  $("#label-unlabelled").addEventListener("change", () => {
    state.label.offset = 0; loadCrops(false).catch(showError);
  });
  document.addEventListener("keydown", onKey);
  window.addEventListener("hashchange", () => { document.body.dataset.ready = ""; route(); });
  try { state.info = await api("/api/v1/web/info"); } catch (e) { showError(e); }
  await checkToken();
  await route();
}

main();
