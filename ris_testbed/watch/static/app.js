// The live view: draws /api/layout once, then polls /api/state (about 10 times a second) and
// updates the RIS map, the power plot, the scan map and the counters. Read-only: only GETs.
// What it shows came off the network: it is only ever set as text (textContent, attributes of
// elements made here), never parsed as HTML; the server's Content-Security-Policy backs this up.
"use strict";

const POLL_MS = 80;
const POWER_POINTS = 600; // samples drawn on the power plot at once
const HISTORY_POINTS = 50000; // samples kept to scroll back to (a replay's: all of a usual run's)
const STATE_COLOURS = ["#1e88e5", "#fdd835", "#43a047", "#e53935", "#8e24aa", "#00acc1", "#fb8c00", "#6d4c41",
  "#3949ab", "#c0ca33", "#d81b60", "#00897b", "#5e35b1", "#f4511e", "#546e7a", "#7cb342"];
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
const SVG_NS = "http://www.w3.org/2000/svg";
// several UEs (`ues:`): each UE's marker and power trace, by instance (the first's as one UE's)
const UE_COLOURS = ["#ff6f00", "#6a1b9a", "#00897b", "#c2185b", "#5d4037", "#3949ab", "#afb42b", "#455a64"];

const view = {
  layout: null, cursor: 0, updates: 0, elements: [], cells: [], states: [], trialSet: new Set(),
  power: [], recorded: new Map(), last: null, errors: 0, paused: false, samples: 0, peerCells: new Map(),
  held: false, end: null, recordedAt: new Map(), run: null,
  uePower: new Map(), ueMarks: new Map(), ueRows: new Map(), // instance -> UE beyond the first's trace, marker, row
};
window.__watch = view;

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function html(name, attrs, parent, text) { // an HTML element (the SVG ones are el's)
  const e = document.createElement(name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}

function fmt(v, digits, unit) {
  if (v === null || v === undefined || !isFinite(v)) return "\u2013";
  return v.toFixed(digits) + (unit || "");
}

function fmtDuration(s) {
  if (s === null || s === undefined || !isFinite(s)) return "\u2013";
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
  return (h ? h + " h " : "") + (h || m ? m + " min " : "") + r + " s";
}

function viridis(t) {
  t = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(t), VIRIDIS.length - 2), f = t - i;
  const c = VIRIDIS[i].map((a, k) => Math.round(a + (VIRIDIS[i + 1][k] - a) * f));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

// --- the RIS in its geometry: one shape per element, seen from the front (y right, z up) ------------

function drawRis(layout) {
  const svg = document.getElementById("ris");
  const d = layout.spacing_m;
  const ys = layout.y_m, zs = layout.z_m;
  const pad = d;
  const minY = Math.min(...ys) - pad, maxY = Math.max(...ys) + pad;
  const minZ = Math.min(...zs) - pad, maxZ = Math.max(...zs) + pad;
  const scale = 1000; // millimetres in the SVG's user units
  svg.setAttribute("viewBox", `${minY * scale} ${-maxZ * scale} ${(maxY - minY) * scale} ${(maxZ - minZ) * scale}`);
  const r = d * scale;
  const many = ys.length > 400;
  for (let i = 0; i < ys.length; i++) {
    const cx = ys[i] * scale, cy = -zs[i] * scale;
    let shape;
    if (layout.shape === "hexagon") {
      // pointy-top cell of a lattice with horizontal neighbours at distance d: circumradius d/sqrt(3)
      const R = r / Math.sqrt(3) * 0.97, pts = [];
      for (let k = 0; k < 6; k++) {
        const a = Math.PI / 180 * (60 * k - 90);
        pts.push(`${(cx + R * Math.cos(a)).toFixed(3)},${(cy + R * Math.sin(a)).toFixed(3)}`);
      }
      shape = el("polygon", {points: pts.join(" ")}, svg);
    } else if (layout.shape === "square") {
      const s = r * 0.94;
      shape = el("rect", {x: cx - s / 2, y: cy - s / 2, width: s, height: s}, svg);
    } else {
      shape = el("circle", {cx: cx, cy: cy, r: r * 0.45}, svg);
    }
    shape.setAttribute("class", "element");
    shape.setAttribute("data-element", layout.element_ids[i]);
    shape.setAttribute("data-state", "");
    const title = el("title", {}, shape);
    title.textContent = `element ${layout.element_ids[i]}`;
    view.elements.push(shape);
    if (!many) {
      const t = el("text", {x: cx, y: cy}, svg);
      t.textContent = layout.element_ids[i];
      t.style.fontSize = (r * 0.42).toFixed(2) + "px";
    }
  }
  const legend = document.getElementById("legend");
  for (let k = 0; k < layout.num_states; k++) {
    const row = html("div", {"data-state": k}, legend);
    html("span", {}, row).style.background = STATE_COLOURS[k % 16];
    row.appendChild(document.createTextNode(stateName(layout, k)));
  }
  const row = html("div", {}, legend);
  html("span", {class: "trial"}, row);
  row.appendChild(document.createTextNode("under trial"));
  document.getElementById("layout-name").textContent = `${layout.layout} (${ys.length} elements, ${layout.num_states} states)`;
}

function stateName(layout, k) { // a state by its reflection coefficient, amplitude and phase
  const g = (layout.alphabet || [])[k];
  if (!g) return `state ${k}`;
  return `\u0393 = ${Number(g[0]).toFixed(2)} \u2220 ${Number(g[1]).toFixed(0)}\u00b0`;
}

function updateRis(st) {
  const states = st.element_states;
  if (states) {
    for (let i = 0; i < view.elements.length && i < states.length; i++) {
      if (view.states[i] !== states[i]) {
        view.states[i] = states[i];
        view.elements[i].setAttribute("data-state", states[i]);
        view.elements[i].style.fill = STATE_COLOURS[states[i] % 16];
      }
    }
  }
  const trial = new Set(st.subgroup || []);
  for (const i of view.trialSet) if (!trial.has(i)) view.elements[i].classList.remove("trial");
  for (const i of trial) if (i < view.elements.length) view.elements[i].classList.add("trial");
  view.trialSet = trial;
  document.getElementById("ris-caption").textContent = st.phase === "adapting" && trial.size
    ? `trial ${st.trial}: ${trial.size} elements differ from the kept configuration`
    : (states ? "kept configuration" : "no configuration yet");
}

// --- received power against time: each trial's power, kept (green) or reverted (red), P_TS --------

function drawPower(st) {
  const svg = document.getElementById("power");
  const W = svg.clientWidth || 600, H = svg.clientHeight || 260;
  const L = 46, R = 10, T = 8, B = 26;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const end = windowEnd();
  const pts = view.power.slice(Math.max(0, end - POWER_POINTS), end);
  const plot = document.createDocumentFragment();
  const text = (attrs, content) => { el("text", attrs, plot).textContent = content; };
  if (pts.length) {
    const x0 = pts[0].x, x1 = Math.max(pts[pts.length - 1].x, x0 + 1e-6);
    let lo = Infinity, hi = -Infinity;
    for (const p of pts) { if (p.y !== null) { lo = Math.min(lo, p.y); hi = Math.max(hi, p.y); } }
    // every other UE's power over the same abscissa window (its own polyline, in its own colour)
    const others = [...view.uePower].map(([i, q]) => [i, q.filter(p => p.x >= x0 && p.x <= x1)]);
    for (const [, q] of others) for (const p of q) { lo = Math.min(lo, p.y); hi = Math.max(hi, p.y); }
    if (st.threshold_dbm !== null) { lo = Math.min(lo, st.threshold_dbm); hi = Math.max(hi, st.threshold_dbm); }
    if (!isFinite(lo)) { lo = -100; hi = -40; }
    if (hi - lo < 1) { lo -= 0.5; hi += 0.5; }
    const pad = (hi - lo) * 0.06; lo -= pad; hi += pad;
    const sx = x => L + (x - x0) / (x1 - x0) * (W - L - R);
    const sy = y => T + (hi - y) / (hi - lo) * (H - T - B);
    el("line", {class: "axis", x1: L, y1: H - B, x2: W - R, y2: H - B}, plot);
    el("line", {class: "axis", x1: L, y1: T, x2: L, y2: H - B}, plot);
    for (let k = 0; k <= 4; k++) {
      const v = lo + (hi - lo) * k / 4;
      text({x: L - 4, y: sy(v) + 3, "text-anchor": "end"}, v.toFixed(0));
    }
    // a continuous scan's abscissa is the scan time (live and replayed); a stop-and-go replay's the event's number
    const unit = st.mode === "replay" && st.scan_mode !== "continuous" ? "event" : "s";
    text({x: W - R, y: H - 6, "text-anchor": "end"}, `${x1.toFixed(unit === "s" ? 1 : 0)} ${unit}`);
    text({x: L, y: H - 6}, `${x0.toFixed(unit === "s" ? 1 : 0)} ${unit}`);
    text({x: 4, y: T + 8}, "dBm");
    if (st.threshold_dbm !== null) {
      const y = sy(st.threshold_dbm);
      el("line", {class: "threshold", x1: L, y1: y, x2: W - R, y2: y}, plot);
      text({x: W - R - 2, y: y - 3, "text-anchor": "end"}, `P_TS ${st.threshold_dbm}`);
    }
    let line = [], model = [];
    for (const p of pts) if (p.y !== null) line.push(`${sx(p.x).toFixed(1)},${sy(p.y).toFixed(1)}`);
    for (const p of pts) if (p.model !== undefined && p.model !== null) model.push(`${sx(p.x).toFixed(1)},${sy(p.model).toFixed(1)}`);
    if (model.length) el("polyline", {class: "model", points: model.join(" ")}, plot);
    el("polyline", {class: "line", points: line.join(" ")}, plot);
    for (const [i, q] of others) {
      if (!q.length) continue;
      const trace = el("polyline", {class: "line ue-trace", "data-ue": i,
        points: q.map(p => `${sx(p.x).toFixed(1)},${sy(p.y).toFixed(1)}`).join(" ")}, plot);
      trace.style.stroke = UE_COLOURS[i % UE_COLOURS.length];
    }
    for (const p of pts) {
      if (p.y === null || p.kind === "sample") continue;
      const x = sx(p.x), y = sy(p.y);
      if (p.kind === "trial") {
        el("circle", {class: p.kept ? "kept" : "reverted", "data-bit": p.kept ? 0 : 1, cx: x.toFixed(1),
          cy: y.toFixed(1), r: 2.2}, plot);
      } else {
        el("rect", {class: "position", x: (x - 2.5).toFixed(1), y: (y - 2.5).toFixed(1), width: 5, height: 5}, plot);
      }
    }
  }
  svg.replaceChildren(plot);
  svg.setAttribute("data-points", pts.length); // drawn (POWER_POINTS at most, up to the window's end)
  svg.dataset.end = end;
  svg.setAttribute("data-samples", view.samples); // received since the page loaded
  const nk = pts.filter(p => p.kind === "trial" && p.kept).length, nr = pts.filter(p => p.kind === "trial" && !p.kept).length;
  const moving = st.scan_mode === "continuous";
  // [colour, mark, words] pieces of the caption (rebuilt only when its text changes)
  const pieces = [["#2e7d32", "\u25cf", ` kept ${nk}\u2003`], ["#c62828", "\u25cf", ` reverted ${nr}\u2003`]];
  if (moving) pieces.push(["#1e88e5", "\u2014", " measured "], ["#b0bec5", "\u2014", " model (by scan time) "]);
  else pieces.push(["#263238", "\u25a0", " recorded at a position "]);
  pieces.push(["#c62828", "- -", ` P_TS (${pts.length} samples${end < view.power.length ? ", scrolled back" : ""})`]);
  const cap = document.getElementById("power-caption");
  const words = pieces.map(p => p[1] + p[2]).join("");
  if (cap.textContent !== words) {
    cap.replaceChildren();
    for (const [colour, mark, rest] of pieces) {
      html("span", {}, cap, mark).style.color = colour;
      cap.appendChild(document.createTextNode(rest));
    }
  }
}

// The power plot shows POWER_POINTS samples up to the window's end: the newest (following), or
// where the slider holds it (paused live, or a replay's time). The events keep arriving meanwhile.

function windowEnd() {
  return view.end === null ? view.power.length : Math.min(view.end, view.power.length);
}

function windowTime() { // the abscissa at the window's end (null: following the newest)
  if (view.end === null || !view.power.length) return null;
  return view.power[Math.max(0, windowEnd() - 1)].x;
}

function setupControls() {
  const hold = document.getElementById("hold"), scroll = document.getElementById("scroll");
  const replay = view.layout.mode === "replay";
  hold.hidden = replay; // a replay has nothing new to pause: its slider is the run's time
  setText("scroll-label", replay ? "time" : "history");
  hold.addEventListener("click", () => {
    view.held = !view.held;
    view.end = view.held ? view.power.length : null;
    drawControls();
    if (view.last) { drawPower(view.last); updateMap(view.last); updateUes(view.last); }
  });
  scroll.addEventListener("input", () => {
    const v = Number(scroll.value);
    if (!replay) view.held = true; // scrolling back holds the plot there
    view.end = !view.held && v >= view.power.length ? null : v; // a replay's slider at its end: the whole run
    drawControls();
    if (view.last) { drawPower(view.last); updateMap(view.last); updateUes(view.last); }
  });
}

function drawControls() {
  const hold = document.getElementById("hold"), scroll = document.getElementById("scroll");
  const n = view.power.length, end = windowEnd();
  if (scroll.max !== String(n)) scroll.max = String(n);
  if (scroll.value !== String(end)) scroll.value = String(end);
  setText("hold", view.held ? "resume" : "pause");
  hold.setAttribute("aria-pressed", view.held ? "true" : "false");
  const t = windowTime();
  const unit = view.layout.mode === "replay" && view.layout.scan_mode !== "continuous" ? "event" : "s";
  const latest = view.layout.mode === "replay" ? "end" : "newest";
  setText("scroll-at", t === null ? latest : `${t.toFixed(unit === "s" ? 1 : 0)} ${unit}`);
}

// --- the xy area: recorded power per position, the UE's current position ---------------------------

function niceStep(span) { // a round tick step (1, 2 or 5 times a power of ten) giving about 5 ticks
  const raw = span / 5, p = Math.pow(10, Math.floor(Math.log10(raw)));
  return [1, 2, 5, 10].map(m => m * p).find(v => v >= raw);
}

function drawMap(layout) {
  // as `ris-testbed plot` draws its maps: x (away from the RIS) to the right, y up, in cm
  const svg = document.getElementById("map");
  const P = layout.positions_m, s = layout.step_m;
  const xs = P.map(p => p[0]), ys = P.map(p => p[1]);
  const minX = Math.min(...xs) - s / 2, maxX = Math.max(...xs) + s / 2;
  const minY = Math.min(...ys) - s / 2, maxY = Math.max(...ys) + s / 2;
  const k = 1000; // millimetres in the SVG's user units
  const size = Math.max(maxX - minX, maxY - minY) * k, fs = size * 0.045, mL = fs * 4.2, mB = fs * 3.2;
  view.mapFs = fs;
  svg.setAttribute("viewBox", `${minX * k - mL} ${-maxY * k - fs} ${(maxX - minX) * k + mL + fs} ${(maxY - minY) * k + mB + fs}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  for (let i = 0; i < P.length; i++) {
    const c = el("rect", {x: (P[i][0] - s / 2) * k, y: -(P[i][1] + s / 2) * k, width: s * k, height: s * k,
      class: "cell empty", "data-position": i}, svg);
    view.cells.push(c);
  }
  const axes = el("g", {class: "axes"}, svg);
  const line = (x1, y1, x2, y2) => el("line", {class: "axis", x1, y1, x2, y2, "stroke-width": fs * 0.08}, axes);
  const label = (x, y, anchor, content) => {
    const t = el("text", {x: x.toFixed(2), y: y.toFixed(2), "text-anchor": anchor}, axes);
    t.textContent = content;
    t.style.fontSize = fs.toFixed(2) + "px"; // in the map's units (mm), not the page's
  };
  line(minX * k, -minY * k, maxX * k, -minY * k);
  line(minX * k, -minY * k, minX * k, -maxY * k);
  for (const [lo, hi, along] of [[minX, maxX, "x"], [minY, maxY, "y"]]) {
    const step = niceStep((hi - lo) * 100);
    for (let v = Math.ceil(lo * 100 / step) * step; v <= hi * 100 + 1e-9; v += step) {
      const t = Number(v.toFixed(6)).toString();
      if (along === "x") label(v * 10, -minY * k + fs * 1.2, "middle", t);
      else label(minX * k - fs * 0.4, -v * 10 + fs * 0.35, "end", t);
    }
  }
  label((minX + maxX) / 2 * k, -minY * k + fs * 2.6, "middle", "x (cm)");
  label(minX * k - mL + fs * 0.2, -maxY * k + fs * 0.2, "start", "y (cm)");
  if (layout.path_m) { // a continuous scan: the path the UE follows, and the UE as a dot on it
    el("polyline", {class: "path", points: layout.path_m.map(p => `${p[0] * k},${-p[1] * k}`).join(" ")}, svg);
    view.ue = el("circle", {class: "ue moving", r: s * k * 0.3, cx: 0, cy: 0, visibility: "hidden"}, svg);
  } else {
    view.ue = el("rect", {class: "ue", width: s * k, height: s * k, x: 0, y: 0, visibility: "hidden"}, svg);
  }
}

function placeAt(points, t) { // where the last sample up to time t put a UE ([x_m, y_m]), or null
  let lo = 0, hi = points.length; // the first point after t, by bisection (points are in time order)
  while (lo < hi) { const mid = (lo + hi) >> 1; if (points[mid].x <= t) lo = mid + 1; else hi = mid; }
  for (let i = lo - 1; i >= 0; i--) {
    const p = points[i];
    if (p.px !== undefined && p.px !== null && p.py !== null) return [p.px, p.py];
  }
  return null;
}

function sliderPlace(points, x_m, y_m) { // a replay's slider back in time: the UE where it was then
  const t = view.layout.mode === "replay" ? windowTime() : null;
  const at = t === null ? null : placeAt(points, t);
  return at || [x_m, y_m];
}

function updateUe(st) { // a continuous scan: the UE where its last sample (or state) put it
  const k = 1000;
  if (st.ue_x_m === null || st.ue_y_m === null) return;
  const [x_m, y_m] = sliderPlace(view.power, st.ue_x_m, st.ue_y_m);
  view.ue.setAttribute("cx", (x_m * k).toFixed(2));
  view.ue.setAttribute("cy", (-y_m * k).toFixed(2));
  view.ue.setAttribute("visibility", "visible");
  view.ue.dataset.xM = x_m.toFixed(4);
  view.ue.dataset.yM = y_m.toFixed(4);
}

function updateMap(st) {
  if (view.layout.path_m) updateUe(st);
  // a replay's slider back in time: only what was recorded by then
  const t = view.layout.mode === "replay" ? windowTime() : null;
  const shown = t === null ? view.recorded
    : new Map([...view.recorded].filter(([i]) => view.recordedAt.has(i) && view.recordedAt.get(i) <= t));
  const vals = [...view.recorded.values()].filter(v => v !== null);
  if (!vals.length) return;
  let lo = Math.min(...vals), hi = Math.max(...vals);
  if (hi - lo < 1e-9) hi = lo + 1;
  setText("map-caption", `${lo.toFixed(1)} to ${hi.toFixed(1)} dBm (dark to light)` +
    (t === null ? "" : `; recorded by ${document.getElementById("scroll-at").textContent}`));
  for (let i = 0; i < view.cells.length; i++) {
    const c = view.cells[i], v = shown.get(i);
    if (v === undefined) {
      if (!c.classList.contains("empty")) { c.classList.add("empty"); c.style.fill = ""; c.setAttribute("data-power", ""); }
      continue;
    }
    c.classList.remove("empty");
    c.style.fill = v === null ? "#b0bec5" : viridis((v - lo) / (hi - lo));
    c.setAttribute("data-power", v === null ? "" : v.toFixed(2));
  }
  if (view.layout.path_m) return;
  const P = view.layout.positions_m, s = view.layout.step_m, k = 1000;
  const i = Math.min(st.position_index, P.length - 1);
  if (st.mode === "live" && st.run.status !== "finished" && st.position_index < st.positions_total && i >= 0) {
    view.ue.setAttribute("x", (P[i][0] - s / 2) * k);
    view.ue.setAttribute("y", -(P[i][1] + s / 2) * k);
    view.ue.setAttribute("visibility", "visible");
  } else {
    view.ue.setAttribute("visibility", "hidden");
  }
}

// --- several UEs: a marker per UE on the map, labelled with its id (as text), a row per UE ----------

function ueMark(u) { // the marker of a UE beyond the first (made once): a dot and its label
  let m = view.ueMarks.get(u.instance);
  if (!m) {
    const svg = document.getElementById("map"), s = view.layout.step_m, k = 1000;
    const g = el("g", {class: "ue-mark", "data-ue": u.instance, visibility: "hidden"}, svg);
    el("circle", {class: "ue moving", r: s * k * 0.3, cx: 0, cy: 0}, g).style.fill = UE_COLOURS[u.instance % UE_COLOURS.length];
    const t = el("text", {x: 0, y: 0, class: "ue-label"}, g);
    t.style.fontSize = view.mapFs.toFixed(2) + "px";
    m = {g, t};
    view.ueMarks.set(u.instance, m);
  }
  return m;
}

function updateUes(st) {
  const ues = st.ues || [], several = ues.length > 1, k = 1000;
  document.getElementById("ues-panel").hidden = !several;
  if (!several) return; // one UE: the page as it always was
  for (const u of ues) {
    const label = u.id === null ? `UE ${u.instance}` : u.id;
    if (u.instance === 0) {
      view.ue.dataset.ue = "0";
      if (!view.ue0Label) {
        view.ue0Label = el("text", {class: "ue-label", "data-ue": 0}, document.getElementById("map"));
        view.ue0Label.style.fontSize = view.mapFs.toFixed(2) + "px";
      }
      const vis = view.ue.getAttribute("visibility");
      view.ue0Label.setAttribute("visibility", vis);
      const x = Number(view.ue.getAttribute("cx") ?? view.ue.getAttribute("x")), y = Number(view.ue.getAttribute("cy") ?? view.ue.getAttribute("y"));
      view.ue0Label.setAttribute("x", (x + view.mapFs * 0.6).toFixed(2));
      view.ue0Label.setAttribute("y", (y - view.mapFs * 0.6).toFixed(2));
      if (view.ue0Label.textContent !== label) view.ue0Label.textContent = label;
    } else if (u.ue_x_m !== null && u.ue_y_m !== null) {
      const [x_m, y_m] = sliderPlace(view.uePower.get(u.instance) || [], u.ue_x_m, u.ue_y_m);
      const m = ueMark(u), cx = x_m * k, cy = -y_m * k;
      m.g.firstChild.setAttribute("cx", cx.toFixed(2));
      m.g.firstChild.setAttribute("cy", cy.toFixed(2));
      m.t.setAttribute("x", (cx + view.mapFs * 0.6).toFixed(2));
      m.t.setAttribute("y", (cy - view.mapFs * 0.6).toFixed(2));
      if (m.t.textContent !== label) m.t.textContent = label;
      m.g.dataset.xM = x_m.toFixed(4);
      m.g.dataset.yM = y_m.toFixed(4);
      m.g.setAttribute("visibility", "visible");
    }
    let row = view.ueRows.get(u.instance);
    if (!row) {
      const tr = html("tr", {"data-ue": u.instance}, document.getElementById("ues"));
      row = {name: html("th", {}, tr), state: html("td", {}, tr), trials: html("td", {}, tr),
        kept: html("td", {}, tr), power: html("td", {}, tr)};
      // its progress on a line of its own under it (the panel is narrow): done of its total, trials/s, ETA
      const line = html("td", {colspan: 5}, html("tr", {"data-ue-progress": u.instance, class: "ue-progress"},
        document.getElementById("ues")));
      for (const [key, label] of [["done", ""], ["rate", " \u00b7 trials/s "], ["eta", " \u00b7 ETA "]]) {
        if (label) html("span", {}, line, label);
        row[key] = html("span", {class: key}, line);
      }
      row.name.style.color = u.instance ? UE_COLOURS[u.instance % UE_COLOURS.length] : "#1e88e5";
      view.ueRows.set(u.instance, row);
    }
    if (row.name.textContent !== label) { row.name.textContent = label; row.name.title = label; } // (cut short: whole on hover)
    if (row.state.textContent !== u.state) { row.state.textContent = u.state; row.state.className = u.state; }
    if (row.trials.textContent !== String(u.trials)) row.trials.textContent = String(u.trials);
    const kept = `${u.kept_flips} / ${u.reverted}`;
    if (row.kept.textContent !== kept) row.kept.textContent = kept;
    const power = fmt(u.last_power_dbm, 1);
    if (row.power.textContent !== power) row.power.textContent = power;
    // its progress, as the counters give the run's: scan time of its path (or positions) of its total
    const moving = u.path_duration_s !== null, total = u.positions_total === null ? "\u2013" : String(u.positions_total);
    const done = moving ? `${fmt(u.scan_time_s, 1)}/${fmt(u.path_duration_s, 1)} s` : `${u.position_index}/${total}`;
    if (row.done.textContent !== done) row.done.textContent = done;
    const rate = fmt(u.trials_per_s, 1);
    if (row.rate.textContent !== rate) row.rate.textContent = rate;
    const over = u.eta_s === 0; // the server's: nothing left of its path or positions (before rounding)
    const eta = st.mode === "replay" || u.state === "finished" ? (over ? "finished" : "\u2013") : fmtDuration(u.eta_s);
    if (row.eta.textContent !== eta) row.eta.textContent = eta;
  }
}

// --- counters ---------------------------------------------------------------------------------------

function setText(id, text) {
  const e = document.getElementById(id);
  if (e.textContent !== text) e.textContent = text;
  return e;
}

function updateCounters(st) {
  const moving = st.scan_mode === "continuous";
  // a continuous scan: hold tick n/N and scan time along the path (the map's cells fill as it goes)
  const pos = setText("c-positions", moving ? `${st.position_index} / ${st.positions_total}`
    : `${st.positions_recorded} / ${st.positions_total}`);
  pos.dataset.value = st.positions_recorded;
  pos.dataset.index = st.position_index;
  setText("l-positions", moving ? "hold tick" : "positions");
  for (const id of ["r-scantime", "r-samples"]) document.getElementById(id).hidden = !moving;
  if (moving) {
    setText("c-scantime", `${fmt(st.scan_time_s, 1)} / ${fmt(st.path_duration_s, 1)} s`);
    const smp = setText("c-samples", String(st.samples_recorded));
    smp.dataset.value = st.samples_recorded;
  }
  setText("c-trial", String(st.trial));
  setText("c-trials", String(st.trials));
  setText("c-rate", fmt(st.trials_per_s, 1));
  const over = moving ? st.scan_time_s !== null && st.scan_time_s >= st.path_duration_s
    : st.positions_recorded >= st.positions_total;
  setText("c-eta", st.mode === "replay" || st.run.status === "finished" ? (over ? "finished" : "\u2013")
    : fmtDuration(st.eta_s));
  setText("c-kept", `${st.kept_flips} / ${st.reverted}`);
  setText("c-threshold", fmt(st.threshold_dbm, 1, " dBm"));
  setText("c-power", fmt(st.last_power_dbm, 2, " dBm"));
  setText("c-retrans", String(st.counters.retransmissions));
  setText("c-drops", String(st.counters.drops));
  setText("c-acks", `${st.counters.ack_waits ?? 0} / ${st.counters.reasks ?? 0}`);
  setText("c-bad-acks", String(st.counters.bad_acks ?? 0));
  setText("c-spurious", String(st.counters.spurious_retransmissions ?? 0));
  setText("c-lost", String(st.counters.telemetry_lost));
  const peers = document.getElementById("peers");
  for (const [name, p] of Object.entries(st.peers)) {
    let cell = view.peerCells.get(name);
    if (!cell) {
      const row = html("tr", {}, peers);
      html("th", {}, row, name.replace("_", "-"));
      cell = html("td", {"data-peer": name}, row);
      view.peerCells.set(name, cell);
    }
    if (cell.textContent !== p.state) {
      cell.textContent = p.state;
      cell.className = p.state; // unknown, silent, ... style the cell (a class list, never markup)
    }
  }
}

function updateRun(st) { // which run: in the header, as text
  const run = st.run, finished = st.mode === "live" && run.status === "finished";
  const mode = setText("mode", finished ? "finished" : st.mode);
  mode.className = finished ? "finished" : st.mode;
  const parts = [`run ${run.number}`];
  if (run.out_dir) parts.push(run.out_dir);
  if (run.algorithm) parts.push(run.algorithm);
  if (run.threshold_dbm !== null) parts.push(`P_TS ${fmt(run.threshold_dbm, 1, " dBm")}`);
  parts.push(run.mode.replace("_", "-"));
  if (run.run_hash) parts.push(`hash ${run.run_hash.slice(0, 12)}`);
  const e = setText("run", parts.join(" \u00b7 "));
  e.dataset.run = run.id;
  if (run.run_hash) e.title = `run_hash ${run.run_hash}`;
}

// --- the poll loop ----------------------------------------------------------------------------------

function takeEvents(st) {
  if (st.recorded) for (const [i, v] of st.recorded) view.recorded.set(i, v);
  for (const e of st.events) {
    const kind = e[1];
    if (kind === "trial") { view.power.push({x: e[2], y: e[3], kind: "trial", kept: e[8] === 1}); view.samples += 1; }
    else if (kind === "sample") {
      view.power.push({x: e[2], y: e[3], model: e[4], kind: "sample", px: e[5], py: e[6]}); view.samples += 1;
      if (e[9] !== null && e[3] !== null) { view.recorded.set(e[9], e[3]); view.recordedAt.set(e[9], e[2]); }
    }
    else if (kind === "ue") { // a UE beyond the first: [cursor, "ue", x, power_dbm, instance]
      if (!view.uePower.has(e[4])) view.uePower.set(e[4], []);
      const q = view.uePower.get(e[4]);
      q.push({x: e[2], y: e[3], px: e[5] ?? null, py: e[6] ?? null});
      if (q.length > HISTORY_POINTS) q.splice(0, q.length - HISTORY_POINTS);
    }
    else if (kind === "position") {
      view.power.push({x: e[2], y: e[3], kind: "position"}); view.recorded.set(e[4], e[3]); view.samples += 1;
      view.recordedAt.set(e[4], e[2]);
    }
  }
  const over = view.power.length - HISTORY_POINTS;
  if (over > 0) {
    view.power.splice(0, over);
    if (view.end !== null) view.end = Math.max(0, view.end - over); // held on the same samples
  }
  view.cursor = st.cursor;
}

async function poll() {
  if (view.paused) { // held still (e.g. while a screenshot is taken): no fetch, no redraw
    setTimeout(poll, POLL_MS);
    return;
  }
  try {
    const r = await fetch(`/api/state?since=${view.cursor}`, {cache: "no-store"});
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
    const st = await r.json();
    if (view.run === null) view.run = st.run.number;
    if (st.generation !== view.layout.generation || st.cursor < view.cursor || st.run.number !== view.run) {
      location.reload(); // another run (a new demo, a new ue-agent run, a restarted watch): draw it afresh
      return;
    }
    takeEvents(st);
    updateRis(st);
    updateCounters(st);
    drawPower(st);
    drawControls();
    updateMap(st);
    updateUes(st);
    updateRun(st);
    view.last = st;
    view.updates += 1;
    document.body.dataset.updates = view.updates;
    setText("status", st.mode === "replay" ? `run ${st.step}` : `UE ${st.step}, controller ${st.phase}`);
  } catch (err) {
    view.errors += 1;
    setText("status", `no answer from the watch process (${err.message})`);
  }
  setTimeout(poll, POLL_MS);
}

async function start() {
  const r = await fetch("/api/layout");
  view.layout = await r.json();
  drawRis(view.layout);
  drawMap(view.layout);
  setupControls();
  document.body.dataset.elements = view.elements.length;
  poll();
}

start();
