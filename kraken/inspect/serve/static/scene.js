// The scene page: raster layers as stacked transparent PNGs (inspect render's colours), the vector
// map, every agent's history and future trails, agents and predicted modes as SVG over them, in
// raster pixels (viewBox 0 0 S S).
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const app = document.getElementById("app");
const sceneId = app.dataset.scene;

function el(tag, attrs = {}, parent = null, text = null) {
  const node = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== null) node.textContent = text;
  if (parent) parent.appendChild(node);
  return node;
}
const pts = (list) => list.map((p) => p[0] + "," + p[1]).join(" ");

function agentText(a, metricsByFile) {
  const flags = [a.sdc && "sdc", a.predict && "to predict (difficulty " + a.difficulty + ")", a.interest && "object of interest"]
    .filter(Boolean).join(", ");
  let text = `agent id ${a.id} (track ${a.track_index}) ${a.type}${flags ? "\n" + flags : ""}
x ${a.x} m, y ${a.y} m (scene frame)
heading ${a.heading} rad, speed ${a.speed} m/s
velocity (${a.vx}, ${a.vy}) m/s
size ${a.length} x ${a.width} m
history valid ${a.history_valid}/11` + (a.future_valid !== undefined ? `, future valid ${a.future_valid}/80` : "");
  for (const [label, m] of metricsByFile) {
    if (!m) continue;
    for (const [step, v] of Object.entries(m)) {
      text += `\n${label} @${step}: minADE ${v.min_ade} m, minFDE ${v.min_fde} m, ${v.miss ? "miss" : "hit"}`;
    }
  }
  return text;
}

// Crisp one-pixel lines in the features' own colours (as inspect render --vectors draws them):
// anti-aliased, a thin line blends into the grey lane channel under it.
function drawVectorMap(svg, scene) {
  const g = el("svg:g", { class: "vector-map", "shape-rendering": "crispEdges" }, svg);
  const colors = scene.vector_colors;
  for (const f of scene.vector_map.features) {
    const attrs = { class: f.kind, "data-id": f.id, fill: "none", stroke: colors[f.kind], "stroke-width": 0.5 };
    if (f.kind === "stop_sign") {
      el("svg:circle", { ...attrs, cx: f.points[0][0], cy: f.points[0][1], r: 2 }, g);
    } else if (f.points.length > 1) {
      el(f.closed ? "svg:polygon" : "svg:polyline", { ...attrs, points: pts(f.points) }, g);
    }
  }
  for (const s of scene.vector_map.signals) {
    el("svg:circle", { class: "signal", "data-lane": s.lane, "data-state": s.state, cx: s.point[0], cy: s.point[1], r: 1.3,
      fill: scene.signal_colors[s.color], stroke: "#000", "stroke-width": 0.3 }, g);
  }
  return g;
}

// Every agent's history (its type's colour) and ground-truth future (white) from its box; the
// SDC's, the tracks to predict's and the objects of interest's stronger than the others'.
function drawTrails(svg, scene, colors) {
  const g = el("svg:g", { class: "trajectories" }, svg);
  for (const a of scene.agents) {
    const strong = a.sdc || a.predict || a.interest;
    const width = strong ? 0.9 : 0.5, opacity = strong ? 0.9 : 0.55;
    if (a.future && a.future.length)
      el("svg:polyline", { class: "future", "data-id": a.id, points: pts([a.centre, ...a.future]), fill: "none",
        stroke: "#fff", "stroke-width": width, "stroke-opacity": opacity }, g);
    if (a.history.length > 1)
      el("svg:polyline", { class: "history", "data-id": a.id, points: pts(a.history), fill: "none",
        stroke: colors[a.type] || "#aaa", "stroke-width": width, "stroke-opacity": opacity }, g);
  }
  return g;
}

function drawAgents(svg, scene, colors, info, metricsOf) {
  const g = el("svg:g", { class: "agents" }, svg);
  for (const a of scene.agents) {
    const node = el("svg:g", { class: "agent", "data-id": a.id, "data-type": a.type }, g);
    const stroke = a.sdc ? "#fff" : a.interest ? "#ffff78" : "#000";
    el("svg:polygon", { class: "body", points: pts(a.box), fill: colors[a.type] || "#aaa", stroke,
      "stroke-width": a.sdc || a.interest ? 0.9 : 0.4 }, node);
    el("svg:line", { x1: a.centre[0] + (a.front[0] - a.centre[0]) * 0.5, y1: a.centre[1] + (a.front[1] - a.centre[1]) * 0.5,
      x2: a.front[0], y2: a.front[1], stroke: "#fff", "stroke-width": 0.5 }, node);
    if (a.predict) el("svg:text", { x: a.centre[0] + 3, y: a.centre[1] + 7, fill: "#ffff78", class: "label" }, node, "P" + a.difficulty);
    if (a.interest) el("svg:text", { x: a.centre[0] + 3, y: a.centre[1] - 3, fill: "#ffff78", class: "label" }, node, "I");
    el("svg:title", {}, node, `${a.type} ${a.id}`);
    const show = () => { info.textContent = agentText(a, metricsOf(a.id)); };
    node.addEventListener("mouseenter", show);
    node.addEventListener("click", () => { show(); info.dataset.pinned = a.id; });
  }
  return g;
}

function drawPredictions(svg, file, colors) {
  const g = el("svg:g", { class: "predictions", "data-file": file.label }, svg);
  for (const agent of file.agents) {
    const modes = [...agent.modes].reverse(); // least likely first: the best on top
    for (const m of modes) {
      const color = colors[m.rank % colors.length];
      el("svg:polyline", { class: "mode", "data-agent": agent.id, "data-rank": m.rank, points: pts(m.points), fill: "none",
        stroke: color, "stroke-width": 0.8 }, g);
      const end = m.points[m.points.length - 1];
      el("svg:circle", { cx: end[0], cy: end[1], r: 1.2, fill: color }, g);
      if (m.rank < 3) el("svg:text", { x: end[0] + 2, y: end[1] - 2, fill: color, class: "probability" }, g, m.probability.toFixed(2));
    }
  }
  return g;
}

function metricsTable(file, parent) {
  const table = el("table", { class: "metrics", "data-file": file.label }, parent);
  const head = el("tr", {}, el("thead", {}, table));
  for (const h of ["agent", "modes (probability)", "minADE 8 s", "minFDE 8 s", "miss 8 s", "minADE 3 s", "minFDE 3 s", "miss 3 s"])
    el("th", {}, head, h);
  const body = el("tbody", {}, table);
  for (const a of file.agents) {
    const tr = el("tr", { "data-agent": a.id }, body);
    el("td", {}, tr, String(a.id));
    el("td", {}, tr, a.modes.map((m) => m.probability.toFixed(2)).join(" "));
    for (const step of ["8 s", "3 s"]) {
      const m = a.metrics && a.metrics[step];
      el("td", { class: "n" }, tr, m ? m.min_ade.toFixed(2) : "-");
      el("td", { class: "n" }, tr, m ? m.min_fde.toFixed(2) : "-");
      el("td", {}, tr, m ? (m.miss ? "miss" : "hit") : "-");
    }
  }
  if (file.note) el("p", { class: "note" }, parent, file.note);
}

function rawBox(t, i) {
  const u = t.u[i], v = t.v[i], a = t.a[i], l = t.l[i] / 2, w = t.w[i] / 2;
  const f = [Math.cos(a), -Math.sin(a)], s = [-Math.sin(a), -Math.cos(a)];
  return [[l, w], [l, -w], [-l, -w], [-l, w]].map(([dl, dw]) => [u + f[0] * dl + s[0] * dw, v + f[1] * dl + s[1] * dw]);
}

async function main() {
  const response = await fetch(`/api/scene/${encodeURIComponent(sceneId)}.json`);
  if (!response.ok) {
    app.innerHTML = "";
    el("p", { class: "error", id: "error" }, app, (await response.text()).replace(/<[^>]*>/g, " ").trim());
    return;
  }
  const scene = await response.json();
  app.innerHTML = "";
  const layout = el("div", { id: "layout" }, app);
  const controls = el("div", { id: "controls" }, layout);
  const files = scene.predictions.length ? scene.predictions : [null];
  if (files.length > 1) layout.classList.add("pair"); // two files side by side: smaller stages
  const panels = files.map((file, n) => {
    const panel = el("div", { class: "panel", "data-panel": n }, layout);
    el("h3", {}, panel, file ? `predictions: ${file.label} (${file.file})` : "scene");
    const stage = el("div", { class: "stage" }, panel);
    const images = {};
    for (const layer of scene.layers) {
      const img = el("img", { class: "layer", "data-layer": layer.name, alt: layer.name }, stage);
      img.style.display = "none";
      images[layer.name] = img;
    }
    const svg = el("svg:svg", { viewBox: `0 0 ${scene.size} ${scene.size}`, class: "vectors" }, stage);
    return { file, panel, stage, images, svg };
  });
  const info = el("div", { id: "info" }, null, "hover over or click an agent");

  // Layer toggles, shared by the panels; a layer's image is fetched the first time it is shown.
  el("h3", {}, controls, "raster channels");
  for (const layer of scene.layers) {
    const label = el("label", {}, controls);
    const box = el("input", { type: "checkbox", id: `layer-${layer.name}`, "data-layer": layer.name }, label);
    box.checked = layer.default;
    el("span", { class: "swatch", style: `background:${layer.swatch}` }, label);
    label.appendChild(document.createTextNode(layer.name));
    const apply = () => {
      for (const p of panels) {
        const img = p.images[layer.name];
        if (box.checked && !img.getAttribute("src")) img.src = `/layer/${encodeURIComponent(sceneId)}/${layer.name}.png`;
        img.style.display = box.checked ? "" : "none";
      }
    };
    box.addEventListener("change", apply);
    apply();
  }

  const metricsOf = (id) => scene.predictions.map((f) => [f.label, (f.agents.find((a) => a.id === id) || {}).metrics]);
  el("h3", {}, controls, "vectors");
  // [checkbox id, label, what it shows, shown at first]
  const toggles = [];
  if (scene.vector_map) toggles.push(["show-vector-map", "vector map", "g.vector-map", false]);
  toggles.push(["show-trails", "history and future trails", "g.trajectories", true], ["show-agents", "agents", "g.agents", true]);
  if (scene.predictions.length) toggles.push(["show-predictions", "predicted modes", "g.predictions", true]);
  for (const p of panels) {
    // Bottom to top: the map, the trails, the modes, the boxes (as inspect render draws them).
    if (scene.vector_map) drawVectorMap(p.svg, scene);
    drawTrails(p.svg, scene, scene.agent_colors);
    if (p.file) drawPredictions(p.svg, p.file, scene.mode_colors);
    drawAgents(p.svg, scene, scene.agent_colors, info, metricsOf);
  }
  for (const [id, text, selector, shown] of toggles) {
    const label = el("label", {}, controls);
    const box = el("input", { type: "checkbox", id }, label);
    box.checked = shown;
    label.appendChild(document.createTextNode(text));
    const apply = () => {
      for (const p of panels) for (const g of p.svg.querySelectorAll(selector)) g.style.display = box.checked ? "" : "none";
    };
    box.addEventListener("change", apply);
    apply();
  }
  el("p", {}, controls, `${scene.agents.length} agents · ${scene.north_up ? "north up" : "rotated to the SDC"} · ` +
    `${scene.resolution} m/px`);
  controls.appendChild(info);
  for (const p of panels) if (p.file) metricsTable(p.file, p.panel);

  if (scene.raw) await setUpTime(scene, panels, controls);
  app.dataset.ready = "1";
}

async function setUpTime(scene, panels, controls) {
  const response = await fetch(`/api/raw/${encodeURIComponent(sceneId)}.json`);
  const box = el("div", { id: "time" }, controls);
  if (!response.ok) {
    el("p", { class: "error" }, box, (await response.text()).replace(/<[^>]*>/g, " ").trim());
    return;
  }
  const raw = await response.json();
  el("h3", {}, box, "time (raw record)");
  const slider = el("input", { type: "range", id: "time-slider", min: 0, max: raw.steps - 1, value: raw.current, step: 1 }, box);
  const play = el("button", { id: "play", type: "button" }, box, "play");
  const label = el("div", { id: "time-label" }, box);
  const groups = panels.map((p) => el("svg:g", { class: "raw" }, p.svg));
  const draw = () => {
    const i = Number(slider.value);
    const seconds = ((i - raw.current) / 10).toFixed(1);
    label.textContent = `step ${i} of ${raw.steps - 1} (t = ${seconds} s)`;
    for (const g of groups) {
      g.replaceChildren();
      for (const t of raw.tracks) {
        if (t.u[i] === null) continue;
        el("svg:polygon", { class: "raw-box", "data-id": t.id, points: pts(rawBox(t, i)), fill: "none",
          stroke: scene.agent_colors[t.type] || "#aaa", "stroke-width": 0.7 }, g);
      }
    }
    for (const p of panels) for (const g of p.svg.querySelectorAll("g.agents")) g.style.opacity = i === raw.current ? 1 : 0.35;
  };
  slider.addEventListener("input", draw);
  let timer = null;
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
    play.textContent = "pause";
    timer = setInterval(() => {
      slider.value = (Number(slider.value) + 1) % raw.steps;
      draw();
    }, 100);
  });
  draw();
}

main().catch((err) => { app.textContent = "error: " + err; });
