// splinegon live map: the page side of `splinegon watch --http` (service/web/server.py).
//
// A websocket from the server brings batches of messages (a JSON array per
// frame): samples of splinegon/<v>/{map,state,mission,events} as they reached
// the server, each stamped `rx` (server wall clock, s), and alive, frame,
// track, bus and latlon messages. The page keeps a model per vehicle and
// redraws the SVG at most once per animation frame; after each redraw it
// records, for every sample drawn, its key, seq, rx and the time it was drawn
// (Date.now(), ms) in window.splinegonStats.draws, so that sample-to-screen
// latency can be read off the page (same machine, same wall clock).
//
// Frame: ENU metres about the reference origin the server chose (the fleet
// map's, else the first vehicle map's); each vehicle's own ENU is moved by
// the offset the server computed with pymap3d. Lat/lon under the pointer is
// asked of the server (pymap3d), not computed here.
"use strict";

(function () {
  const SVGNS = "http://www.w3.org/2000/svg";
  const TRACK_POINTS = 2000;      // recent track kept per vehicle
  const TRACK_STEP_M = 2.0;       // spacing of the kept track points, m
  const EVENTS_SHOWN = 8;         // last events listed per vehicle
  const STATS_KEPT = 20000;       // draw stamps kept in window.splinegonStats
  const STALE_S = 3.0;            // a vehicle with no state for this long (wall s) is marked stale
  const RECONNECT_MS = [250, 2000];  // websocket reconnect backoff: first, max
  const FIT_MARGIN = 0.08;        // share of the view left round the fitted content

  const stats = window.splinegonStats = {
    draws: [],            // {key, kind, vehicle, seq, rx, recv, drawn}: rx s, recv and drawn ms (Date.now())
    wsConnects: 0, messages: 0, samples: 0, redraws: 0, lastDraw: 0,
  };

  const $ = (id) => document.getElementById(id);
  const svg = $("map"), world = $("world"), layerV = $("layer-vehicles"), layerF = $("layer-fleet");

  // -- the model -------------------------------------------------------------
  let vehicles = new Map();   // name -> vehicle model
  let fleet = null;           // the fleet map document, if one appeared
  let frame = { ref: null, fleet: false, offsets: {} };
  let bus = null;
  let pending = [];           // samples received, not yet drawn
  let dirty = false;
  const view = { auto: true, cx: 0, cy: 0, s: 1 };   // centre (ENU m) and px per m

  function vehicle(name) {
    let v = vehicles.get(name);
    if (!v) {
      v = { name, alive: null, map: null, state: null, stateAt: 0, mission: null, events: [],
            track: [], orbit: [], dom: null, card: null, mapSeq: -1, drawnMapSeq: -2 };
      vehicles.set(name, v);
    }
    return v;
  }

  function apply(m) {
    switch (m.type) {
      case "hello":
        vehicles.forEach((v) => { v.dom && v.dom.g.remove(); v.card && v.card.remove(); });
        vehicles = new Map(); fleet = null; layerF.textContent = "";
        break;
      case "bus": bus = m; break;
      case "frame": frame = { ref: m.ref, fleet: m.fleet, offsets: m.offsets || {} }; break;
      case "alive": vehicle(m.vehicle).alive = m.alive; break;
      case "track": vehicle(m.vehicle).track = m.points.slice(-TRACK_POINTS); break;
      case "latlon": onLatLon(m); return;
      case "sample": sample(m); break;
      default: return;
    }
    dirty = true;
  }

  function sample(m) {
    stats.samples++;
    pending.push({ key: m.key, kind: m.kind, vehicle: m.vehicle, seq: m.seq, rx: m.rx, recv: Date.now() });
    const d = m.data;
    if (m.vehicle === "fleet") { if (m.kind === "map") fleet = d; return; }
    const v = vehicle(m.vehicle);
    if (m.kind === "map") { v.map = d; v.mapSeq = m.seq; }
    else if (m.kind === "state") {
      v.state = d; v.stateAt = Date.now();
      if (isNum(d.x) && isNum(d.y)) {
        const last = v.track[v.track.length - 1];
        if (!last || Math.hypot(d.x - last[0], d.y - last[1]) >= TRACK_STEP_M) {
          v.track.push([d.x, d.y]);
          if (v.track.length > TRACK_POINTS) v.track.splice(0, v.track.length - TRACK_POINTS);
        }
      }
    } else if (m.kind === "mission") {
      v.mission = d;
      if (d && d.orbit_id != null) v.orbit = [d.orbit_id];
    } else if (m.kind === "events") {
      v.events.push(d);
      if (v.events.length > 50) v.events.shift();
      if (d.kind === "orbit") v.orbit = d.obstacle_ids || (d.obstacle_id != null ? [d.obstacle_id] : []);
    }
  }

  const isNum = (x) => typeof x === "number" && isFinite(x);

  // which obstacles a vehicle is circling now: its state's mode is "orbit" and
  // the state's orbit_id (where the service sends one), else the last orbit
  // event or mission seen, names them
  function obstacleState(v, o) {
    const st = v.state || {};
    const targets = st.orbit_id != null ? [st.orbit_id] : v.orbit;
    if (st.mode === "orbit" && targets.indexOf(o.id) >= 0) return "orbiting";
    return o.closed ? "closed" : "open";
  }

  // -- the websocket -----------------------------------------------------------
  let ws = null, backoff = RECONNECT_MS[0], latlonId = 0, latlonBusy = false, latlonWanted = null;

  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    ws = new WebSocket(url);
    document.body.dataset.ws = "connecting";
    ws.onopen = () => {
      stats.wsConnects++; backoff = RECONNECT_MS[0]; latlonBusy = false;
      document.body.dataset.ws = "open"; document.body.dataset.wsConnects = stats.wsConnects;
      badge($("status-ws"), "page: live", "ok");
    };
    ws.onmessage = (e) => {
      let batch;
      try { batch = JSON.parse(e.data); } catch (err) { return; }
      for (const m of (Array.isArray(batch) ? batch : [batch])) { stats.messages++; apply(m); }
      schedule();
    };
    ws.onclose = () => {
      document.body.dataset.ws = "closed";
      badge($("status-ws"), "page: reconnecting", "bad");
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, RECONNECT_MS[1]);
    };
    ws.onerror = () => { try { ws.close(); } catch (err) { /* closing already */ } };
  }

  function badge(el, text, cls) { el.textContent = text; el.className = "badge " + (cls || ""); }

  // -- drawing -------------------------------------------------------------------
  let scheduled = false;
  function schedule() {
    if (scheduled || !dirty) return;
    scheduled = true;
    // a hidden tab runs no animation frames: the timer draws then
    const t = setTimeout(run, 250);
    requestAnimationFrame(run);
    function run() { clearTimeout(t); if (scheduled) { scheduled = false; draw(); } }
  }

  function el(parent, tag, cls) {
    const e = document.createElementNS(SVGNS, tag);
    if (cls) e.setAttribute("class", cls);
    parent.appendChild(e);
    return e;
  }

  const pts = (a) => a.map((p) => p[0].toFixed(2) + "," + p[1].toFixed(2)).join(" ");
  const off = (name) => frame.offsets[name] || [0, 0];

  function bbox() {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (p, dx, dy, r) => {
      if (!p || !isNum(p[0]) || !isNum(p[1])) return;
      r = r || 0;
      x0 = Math.min(x0, p[0] + dx - r); x1 = Math.max(x1, p[0] + dx + r);
      y0 = Math.min(y0, p[1] + dy - r); y1 = Math.max(y1, p[1] + dy + r);
    };
    vehicles.forEach((v) => {
      const [dx, dy] = off(v.name);
      if (v.map) for (const o of v.map.obstacles || []) for (const p of o.polyline || o.vertices || []) add(p, dx, dy, o.bound_m);
      for (const p of v.track) add(p, dx, dy);
      if (v.state) add([v.state.x, v.state.y], dx, dy, 30);
      if (v.mission && v.mission.plan) for (const p of v.mission.plan.points || []) add(p, dx, dy);
    });
    if (fleet) for (const o of fleet.obstacles || []) for (const p of o.polyline || []) add(p, 0, 0);
    return isFinite(x0) ? [x0, y0, x1, y1] : null;
  }

  function fit() {
    const b = bbox(), W = svg.clientWidth || 800, H = svg.clientHeight || 600;
    if (!b) return;
    const w = Math.max(b[2] - b[0], 50), h = Math.max(b[3] - b[1], 50);
    view.s = Math.min(W / w, H / h) * (1 - 2 * FIT_MARGIN);
    view.cx = (b[0] + b[2]) / 2; view.cy = (b[1] + b[3]) / 2;
  }

  function toScreen() {
    const W = svg.clientWidth || 800, H = svg.clientHeight || 600;
    return { tx: W / 2 - view.cx * view.s, ty: H / 2 + view.cy * view.s, W, H };
  }

  function drawObstacles(g, obstacles, v, s) {
    g.textContent = "";
    for (const o of obstacles || []) {
      const ring = o.polyline && o.polyline.length ? o.polyline : (o.vertices || []);
      const st = v ? obstacleState(v, o) : (o.closed ? "closed" : "open");
      const og = el(g, "g", "obstacle");
      og.dataset.vehicle = v ? v.name : "fleet";
      og.dataset.id = o.id; og.dataset.state = st;
      og.dataset.vertices = (o.vertices || []).length;
      og.dataset.bound = isNum(o.bound_m) ? o.bound_m : "";
      if (ring.length >= 2) {
        const band = el(og, "polygon", "band");
        band.setAttribute("points", pts(ring));
        band.setAttribute("stroke-width", Math.max(2 * (o.bound_m || 0), 0.01));
        const edge = el(og, "polygon", "edge");
        edge.setAttribute("points", pts(ring));
      }
      for (const p of o.vertices || []) {
        const c = el(og, "circle", "vtx");
        c.setAttribute("cx", p[0]); c.setAttribute("cy", p[1]); c.setAttribute("r", 2.5 / s);
      }
      const c = centroid(o.vertices || ring);
      if (c) label(og, c, `#${o.id} ${st}${isNum(o.bound_m) ? " ±" + o.bound_m.toFixed(1) + " m" : ""}`, s);
    }
  }

  function centroid(a) {
    if (!a.length) return null;
    let x = 0, y = 0;
    for (const p of a) { x += p[0]; y += p[1]; }
    return [x / a.length, y / a.length];
  }

  function label(g, p, text, s) {
    const t = el(g, "text");
    t.setAttribute("transform", `translate(${p[0]},${p[1]}) scale(${1 / s},${-1 / s})`);
    t.setAttribute("text-anchor", "middle");
    t.textContent = text;
  }

  function drawVehicle(v, s, scaleChanged) {
    if (!v.dom) {
      const g = el(layerV, "g", "vframe");
      v.dom = { g, obst: el(g, "g", "obstacles"), mission: el(g, "polyline", "mission"),
                track: el(g, "polyline", "track"), pbound: el(g, "circle", "pbound"),
                veh: el(g, "g", "vehicle") };
      const body = el(v.dom.veh, "path", "body");
      body.setAttribute("d", "M 11 0 L -7 6 L -4 0 L -7 -6 Z");   // px, pointing along +x (the heading)
      v.dom.label = el(v.dom.veh, "text");
      v.dom.veh.dataset.vehicle = v.name;
    }
    const d = v.dom, [dx, dy] = off(v.name);
    d.g.setAttribute("transform", `translate(${dx},${dy})`);
    d.g.dataset.vehicle = v.name;
    const orbitKey = (v.state && v.state.mode) + "|" + (v.state && v.state.orbit_id) + "|" + v.orbit.join(",");
    if (v.map && (v.mapSeq !== v.drawnMapSeq || scaleChanged || orbitKey !== v.drawnOrbit)) {
      drawObstacles(d.obst, v.map.obstacles, v, s);
      v.drawnMapSeq = v.mapSeq; v.drawnOrbit = orbitKey;
    }
    const plan = v.mission && v.mission.plan && v.mission.plan.points;
    d.mission.setAttribute("points", plan && plan.length ? pts(plan) : "");
    d.track.setAttribute("points", v.track.length ? pts(v.track) : "");
    const st = v.state;
    const has = st && isNum(st.x) && isNum(st.y);
    d.veh.style.display = has ? "" : "none";
    d.pbound.style.display = has && isNum(st.bound_m) ? "" : "none";
    d.veh.dataset.alive = String(v.alive !== false);
    d.veh.dataset.mode = st && st.mode || "";
    if (has) {
      const hdg = isNum(st.heading) ? st.heading * 180 / Math.PI : 0;
      d.veh.setAttribute("transform", `translate(${st.x},${st.y}) rotate(${hdg}) scale(${1 / s})`);
      d.veh.dataset.x = st.x.toFixed(1); d.veh.dataset.y = st.y.toFixed(1);
      if (isNum(st.bound_m)) {
        d.pbound.setAttribute("cx", st.x); d.pbound.setAttribute("cy", st.y);
        d.pbound.setAttribute("r", Math.max(st.bound_m, 0));
      }
      d.label.setAttribute("transform", `rotate(${-hdg}) scale(1,-1) translate(0,-12)`);
      d.label.setAttribute("text-anchor", "middle");
      d.label.textContent = v.name;
    }
  }

  function fmt(x, n) { return isNum(x) ? x.toFixed(n === undefined ? 1 : n) : "–"; }

  function describe(e) {
    const bits = [];
    for (const k of ["obstacle_id", "plan", "reason", "items"]) if (e[k] != null && e[k] !== "") bits.push(`${k === "obstacle_id" ? "#" : ""}${e[k]}`);
    return `t=${fmt(e.t)} ${e.kind}${bits.length ? " " + bits.join(" ") : ""}`;
  }

  function drawCard(v) {
    if (!v.card) {
      v.card = document.createElement("section");
      v.card.className = "card";
      v.card.innerHTML = '<h2><span class="dot"></span><span class="name"></span><span class="mode"></span></h2>' +
        '<dl></dl><div class="mission-line"></div><ol class="events"></ol>';
      v.card.querySelector(".name").textContent = v.name;
      $("side").appendChild(v.card);
    }
    const c = v.card, st = v.state || {};
    c.dataset.vehicle = v.name;
    c.dataset.alive = String(v.alive);
    const stale = v.stateAt && (Date.now() - v.stateAt) / 1000 > STALE_S;
    c.dataset.mode = st.mode || "";
    c.querySelector(".mode").textContent = (st.mode || "?") + (v.alive === false ? " · offline" : stale ? " · stale" : "");
    const obs = (v.map && v.map.obstacles) || [];
    const rows = [
      ["t", fmt(st.t) + " s"], ["ENU", `${fmt(st.x)}, ${fmt(st.y)} m`], ["lat/lon", `${fmt(st.lat, 6)}, ${fmt(st.lon, 6)}`],
      ["heading", isNum(st.heading) ? fmt(((90 - st.heading * 180 / Math.PI) % 360 + 360) % 360, 0) + "° compass" : "–"],
      ["σx σy", `${fmt(st.sigma_x, 2)} ${fmt(st.sigma_y, 2)} m`], ["99 % bound", fmt(st.bound_m, 2) + " m"],
      ["obstacles", `${obs.length} (${obs.filter((o) => o.closed).length} closed)`],
      ["link", st.link === undefined ? "–" : st.link ? "ok" : "lost"],
    ];
    c.querySelector("dl").innerHTML = rows.map(([k, x]) => `<dt>${k}</dt><dd>${esc(x)}</dd>`).join("");
    const m = v.mission;
    c.querySelector(".mission-line").textContent = m
      ? `mission t=${fmt(m.t)}: ${(m.items || []).length} items` +
        (m.plan ? `, ${m.plan.kind} (${m.plan.reason})` + (isNum(m.plan.length) ? `, ${fmt(m.plan.length, 0)} m` : "") : "")
      : "no mission uploaded yet";
    c.querySelector(".events").innerHTML = v.events.slice(-EVENTS_SHOWN).reverse().map((e) => `<li>${esc(describe(e))}</li>`).join("");
  }

  const esc = (s) => String(s).replace(/[&<>"]/g, (ch) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[ch]));

  function niceLength(m) {
    const p = Math.pow(10, Math.floor(Math.log10(m)));
    for (const k of [1, 2, 5, 10]) if (k * p >= m) return k * p;
    return 10 * p;
  }

  let lastS = null;
  function draw() {
    dirty = false;
    if (view.auto) fit();
    const s = view.s, { tx, ty, W, H } = toScreen();
    const scaleChanged = lastS === null || Math.abs(s / lastS - 1) > 0.02;
    if (scaleChanged) lastS = s;
    world.setAttribute("transform", `matrix(${s} 0 0 ${-s} ${tx} ${ty})`);
    let nObs = 0, nAlive = 0;
    vehicles.forEach((v) => {
      drawVehicle(v, lastS, scaleChanged);
      drawCard(v);
      nObs += ((v.map && v.map.obstacles) || []).length;
      if (v.alive !== false) nAlive++;
    });
    if (fleet && (scaleChanged || fleet !== layerF._doc)) {
      drawObstacles(layerF, fleet.obstacles, null, lastS);
      layerF.setAttribute("class", "fleet"); layerF._doc = fleet;
    }
    $("no-vehicles").style.display = vehicles.size ? "none" : "";
    svg.dataset.obstacles = nObs;
    svg.dataset.vehicles = vehicles.size;
    svg.dataset.vehiclesAlive = nAlive;
    svg.dataset.fleetObstacles = fleet ? (fleet.obstacles || []).length : 0;
    svg.dataset.samples = stats.samples;
    // scale bar: about 120 px, bottom left
    const L = niceLength(120 / s), px = L * s, x0 = 16, y0 = H - 18;
    $("scalebar-path").setAttribute("d", `M ${x0} ${y0 - 6} V ${y0} H ${x0 + px} V ${y0 - 6}`);
    const sbt = $("scalebar-text");
    sbt.setAttribute("x", x0); sbt.setAttribute("y", y0 - 9);
    sbt.textContent = L >= 1000 ? `${L / 1000} km` : `${L} m`;
    svg.dataset.scaleM = L;
    const r = frame.ref;
    $("frame").textContent = r
      ? `frame: ENU m about ${r.lat.toFixed(6)}, ${r.lon.toFixed(6)}, ${r.alt.toFixed(1)} m (${frame.fleet ? "fleet map" : "first map"} origin)`
      : "frame: waiting for a map";
    if (bus) document.body.dataset.routers = bus.routers;
    if (bus) badge($("status-bus"), bus.routers > 0 ? `zenoh: ${bus.routers} router${bus.routers > 1 ? "s" : ""}` : "zenoh: no router", bus.routers > 0 ? "ok" : "bad");
    const now = Date.now();
    for (const p of pending) { p.drawn = now; stats.draws.push(p); }
    if (stats.draws.length > STATS_KEPT) stats.draws.splice(0, stats.draws.length - STATS_KEPT / 2);
    pending = [];
    stats.redraws++; stats.lastDraw = now;
  }

  // -- pointer: ENU and lat/lon, zoom and pan -----------------------------------
  function toWorld(ev) {
    const r = svg.getBoundingClientRect(), { tx, ty } = toScreen();
    return [(ev.clientX - r.left - tx) / view.s, (ty - (ev.clientY - r.top)) / view.s];
  }

  let hoverXY = null;
  function askLatLon(xy) {
    if (!ws || ws.readyState !== 1 || !frame.ref) return;
    if (latlonBusy) { latlonWanted = xy; return; }
    latlonBusy = true; latlonWanted = null;
    ws.send(JSON.stringify({ op: "latlon", id: ++latlonId, x: xy[0], y: xy[1] }));
  }
  function onLatLon(m) {
    latlonBusy = false;
    if (hoverXY && isNum(m.lat)) {
      $("cursor").textContent = `E ${hoverXY[0].toFixed(1)} m  N ${hoverXY[1].toFixed(1)} m  |  ${m.lat.toFixed(6)}, ${m.lon.toFixed(6)}`;
      $("cursor").dataset.lat = m.lat; $("cursor").dataset.lon = m.lon;
    }
    if (latlonWanted) askLatLon(latlonWanted);
  }

  let drag = null;
  svg.addEventListener("mousemove", (ev) => {
    if (drag) {
      view.cx = drag.cx - (ev.clientX - drag.x) / view.s;
      view.cy = drag.cy + (ev.clientY - drag.y) / view.s;
      dirty = true; schedule();
    }
    hoverXY = toWorld(ev);
    $("cursor").textContent = `E ${hoverXY[0].toFixed(1)} m  N ${hoverXY[1].toFixed(1)} m  |  lat/lon …`;
    askLatLon(hoverXY);
  });
  svg.addEventListener("mousedown", (ev) => { view.auto = false; drag = { x: ev.clientX, y: ev.clientY, cx: view.cx, cy: view.cy }; });
  window.addEventListener("mouseup", () => { drag = null; });
  svg.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    view.auto = false;
    const before = toWorld(ev), k = Math.exp(-ev.deltaY * 0.0015);
    view.s *= k;
    const after = toWorld(ev);
    view.cx += before[0] - after[0]; view.cy += before[1] - after[1];
    dirty = true; schedule();
  }, { passive: false });
  svg.addEventListener("dblclick", () => { view.auto = true; dirty = true; schedule(); });
  window.addEventListener("resize", () => { dirty = true; schedule(); });
  // stale marks and the like change with time alone
  setInterval(() => { dirty = true; schedule(); }, 1000);

  connect();
})();
