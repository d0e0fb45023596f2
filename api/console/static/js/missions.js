// Missions: the creation form (geometry drawn on the map or sites from a CSV), the list with each
// mission's progress, abort and resume for a commander, and each finished mission's results on
// the map (PM2.5 heat map, water classes, patrol tracks) and in the Results tab.

import { api, imageUrl } from "./api.js";
import { parseSitesCsv, sitesCollection } from "./map.js";

const ACTIVE = new Set(["queued", "planning", "flying", "evaluating"]);
// GB 3838 classes; worse_than_V (劣V) is water beyond the class V limits (mission/water_eval.class_name)
const WATER_CLASS_COLOURS = { I: "#1565c0", II: "#2e7d32", III: "#f9a825", IV: "#ef6c00", V: "#c62828",
  worse_than_V: "#4a148c" };
const LIST_REFRESH_MS = 2000;

// PM2.5 colour scale: blue (low) -> yellow -> red (high), over the survey's own range
function heatColour(value, lo, hi) {
  const t = hi > lo ? Math.min(1, Math.max(0, (value - lo) / (hi - lo))) : 0.5;
  const stops = [[49, 54, 149], [116, 173, 209], [255, 255, 191], [244, 109, 67], [165, 0, 38]];
  const x = t * (stops.length - 1);
  const k = Math.min(stops.length - 2, Math.floor(x));
  const f = x - k;
  const c = stops[k].map((v, i) => Math.round(v + f * (stops[k + 1][i] - v)));
  return `rgb(${c.join(",")})`;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v; else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
}

export class Missions {
  constructor(view, draw, { mayCommand, confirm, showTab }) {
    this.view = view;
    this.draw = draw;
    this.mayCommand = mayCommand;
    this.confirm = confirm;
    this.showTab = showTab;
    this.missions = new Map();
    this.liveProgress = new Map();
    this.csvSites = null;
    this.shown = null;
    this.form = document.getElementById("mission-form");
    this.error = document.getElementById("mission-error");
    this.listEl = document.getElementById("mission-list");
    this.type = document.getElementById("m-type");
    this.type.addEventListener("change", () => this.typeChanged());
    this.form.addEventListener("submit", (e) => { e.preventDefault(); this.submit(); });
    document.getElementById("draw-area").addEventListener("click", () => this.startDrawing("area"));
    document.getElementById("draw-route").addEventListener("click", () => this.startDrawing("route"));
    document.getElementById("draw-sites").addEventListener("click", () => this.startDrawing("sites"));
    document.getElementById("draw-finish").addEventListener("click", () => draw.finish());
    document.getElementById("draw-clear").addEventListener("click", () => { this.csvSites = null; draw.clear(); });
    document.getElementById("m-sites-csv").addEventListener("change", (e) => this.loadCsv(e.target.files[0]));
    this.typeChanged();
  }

  startDrawing(kind) {
    this.csvSites = null;
    this.draw.start(kind);
  }

  drawChanged(draw) {
    document.getElementById("draw-state").textContent = this.csvSites
      ? `${this.csvSites.length} sites from the CSV` : draw.describe();
    for (const [id, kind] of [["draw-area", "area"], ["draw-route", "route"], ["draw-sites", "sites"]]) {
      document.getElementById(id).classList.toggle("active", draw.mode === kind);
    }
  }

  typeChanged() {
    const type = this.type.value;
    this.form.querySelectorAll("[data-for]").forEach((node) => {
      node.hidden = !node.dataset.for.split(" ").includes(type);
    });
    document.getElementById("draw-area").hidden = type === "water_sampling";
    const altitude = document.getElementById("m-altitude");
    if (type === "water_sampling" && altitude.value === "20") altitude.value = "5";
    if (type !== "water_sampling" && altitude.value === "5") altitude.value = "20";
  }

  async loadCsv(file) {
    if (!file) return;
    try {
      this.csvSites = parseSitesCsv(await file.text());
      this.draw.clear();
      this.error.textContent = "";
      const layer = this.view.layers.drawing;
      this.csvSites.forEach((s) => L.circleMarker([s.lat, s.lon], { radius: 6, color: "#ff6f00" })
        .bindTooltip(`site ${s.id}`).addTo(layer));
      if (this.csvSites.length) this.view.map.fitBounds(this.csvSites.map((s) => [s.lat, s.lon]), { maxZoom: 17 });
    } catch (err) {
      this.csvSites = null;
      this.error.textContent = err.message;
    }
    this.drawChanged(this.draw);
  }

  spec() {
    const type = this.type.value;
    const num = (id) => Number(document.getElementById(id).value);
    const value = (id) => document.getElementById(id).value;
    const spec = { type, vehicles: num("m-vehicles"), altitude_m: num("m-altitude"), speed_mps: num("m-speed") };
    let geometry;
    if (type === "water_sampling" && this.csvSites) {
      geometry = { geometry: sitesCollection(this.csvSites) };
    } else {
      geometry = this.draw.geometry();
      const wanted = { dust_monitoring: ["area"], patrol: ["area", "route"], water_sampling: ["sites"] }[type];
      if (!geometry.error && !wanted.includes(this.draw.kind)) {
        geometry = { error: `a ${type} mission needs ${wanted.join(" or ")} drawn, not ${this.draw.kind}` };
      }
    }
    if (geometry.error) return { error: geometry.error };
    if (type === "dust_monitoring") {
      Object.assign(spec, { area: geometry.geometry, spacing_m: num("m-spacing"), phase: value("m-phase") });
      if (value("m-compare")) spec.compare_with = num("m-compare");
    } else if (type === "patrol") {
      spec[this.draw.kind] = geometry.geometry;
      Object.assign(spec, { spacing_m: num("m-spacing"), formation: value("m-formation"), laps: num("m-laps") });
    } else {
      Object.assign(spec, { sites: geometry.geometry, period: value("m-period"), watershed: value("m-watershed"),
        hover_s: num("m-hover") });
    }
    return { spec };
  }

  async submit() {
    const { spec, error } = this.spec();
    if (error) { this.error.textContent = error; return; }
    this.error.textContent = "";
    const button = document.getElementById("m-submit");
    button.disabled = true;
    try {
      const created = await api("/missions", { method: "POST", body: spec });
      this.error.textContent = "";
      this.draw.clear();
      this.csvSites = null;
      this.missions.set(created.id, created);
      this.renderList();
      this.show(created.id);
    } catch (err) {
      this.error.textContent = `${err.status || ""} ${err.message}`.trim();
    } finally {
      button.disabled = false;
    }
  }

  // progress of the running missions from the telemetry frame, between list refreshes
  live(missions) {
    let changed = false;
    for (const m of missions) {
      if (this.liveProgress.get(m.id) !== m.progress) { this.liveProgress.set(m.id, m.progress); changed = true; }
    }
    if (changed) this.renderProgress();
  }

  startPolling() {
    const tick = async () => {
      try {
        const list = await api("/missions?limit=50");
        const before = [...this.missions.values()].map((m) => `${m.id}:${m.status}:${m.progress}`).join();
        this.missions = new Map(list.map((m) => [m.id, m]));
        const after = list.map((m) => `${m.id}:${m.status}:${m.progress}`).join();
        if (before !== after) this.renderList();
        if (this.shown && this.missions.get(this.shown)?.status === "done" && !this.resultsShownFor) {
          this.showResults(this.shown);
        }
      } catch { /* the link state in the header says why */ }
      this.timer = setTimeout(tick, LIST_REFRESH_MS);
    };
    tick();
  }

  stop() { clearTimeout(this.timer); }

  renderList() {
    this.listEl.replaceChildren(...[...this.missions.values()].sort((a, b) => b.id - a.id).map((m) => this.row(m)));
  }

  renderProgress() {
    for (const [id, progress] of this.liveProgress) {
      const bar = this.listEl.querySelector(`[data-mission="${id}"] .bar div`);
      if (bar) bar.style.width = `${(progress * 100).toFixed(1)}%`;
    }
  }

  row(m) {
    const progress = this.liveProgress.get(m.id) ?? m.progress;
    const buttons = [el("button", { type: "button", onclick: () => this.show(m.id) }, "show")];
    if (m.status === "done") buttons.push(el("button", { type: "button", onclick: () => this.showResults(m.id) }, "results"));
    if (this.mayCommand && ACTIVE.has(m.status)) {
      buttons.push(el("button", { type: "button", class: "abort", onclick: () => this.act(m.id, "abort") }, "abort"));
    }
    if (this.mayCommand && m.status === "interrupted") {
      buttons.push(el("button", { type: "button", class: "resume", onclick: () => this.act(m.id, "resume") }, "resume"));
    }
    return el("div", { class: "mission", "data-mission": m.id, "data-status": m.status },
      el("div", {}, el("b", {}, `#${m.id} ${m.type}`), ` ${m.status} ${(progress * 100).toFixed(0)}%`,
        m.vehicles?.length ? ` · vehicles ${m.vehicles.join(", ")}` : "", ` · ${m.samples ?? 0} samples`),
      el("div", { class: "bar" }, el("div", { style: `width:${(progress * 100).toFixed(1)}%` })),
      m.message ? el("div", { class: "msg" }, m.message) : null,
      el("div", {}, ...buttons));
  }

  async act(id, action) {
    if (!(await this.confirm(`${action} mission ${id}?`))) return;
    try {
      const m = await api(`/missions/${id}/${action}`, { method: "POST" });
      this.missions.set(id, m);
      this.renderList();
    } catch (err) {
      this.error.textContent = `${action} mission ${id}: ${err.message}`;
    }
  }

  // the mission's area / route / sites on the map
  async show(id) {
    const m = await api(`/missions/${id}`);
    this.shown = id;
    this.resultsShownFor = null;
    const layer = this.view.layers.missions;
    layer.clearLayers();
    const style = { color: "#00838f", weight: 2, fillOpacity: 0.08 };
    const geometries = [m.spec.area, m.spec.route, m.spec.sites].filter(Boolean);
    const drawn = L.geoJSON(geometries, {
      style, pointToLayer: (f, latlng) => L.circleMarker(latlng, { ...style, radius: 5 }),
    }).bindTooltip(`mission ${id} (${m.type})`).addTo(layer);
    if (drawn.getBounds().isValid()) this.view.map.fitBounds(drawn.getBounds(), { maxZoom: 18, padding: [20, 20] });
    if (m.status === "done") this.showResults(id);
  }

  async showResults(id) {
    this.resultsShownFor = id;
    const out = document.getElementById("results");
    const layer = this.view.layers.results;
    try {
      const [result, geo] = await Promise.all([api(`/missions/${id}/result`), api(`/missions/${id}/result.geojson`)]);
      layer.clearLayers();
      const type = result.mission.type;
      const parts = [el("h3", {}, `Mission ${id}: ${type}`)];
      if (type === "dust_monitoring") parts.push(...this.dustResults(result, geo, layer));
      else if (type === "water_sampling") parts.push(...(await this.waterResults(result, geo, layer)));
      else parts.push(...this.patrolResults(result, geo, layer));
      out.replaceChildren(el("div", { class: "results", "data-result": id }, ...parts));
    } catch (err) {
      out.replaceChildren(el("p", { class: "error" }, `mission ${id}: ${err.message}`));
    }
  }

  dustResults(result, geo, layer) {
    const stats = result.survey.grid_stats;
    const cells = geo.features.filter((f) => f.properties.kind === "cell");
    L.geoJSON({ type: "FeatureCollection", features: cells }, {
      style: (f) => ({ stroke: false, fillColor: heatColour(f.properties.pm25, stats.min, stats.max), fillOpacity: 0.7 }),
      onEachFeature: (f, l) => l.bindTooltip(`PM2.5 ${f.properties.pm25} µg/m³`),
    }).addTo(layer);
    const legend = el("div", { class: "legend" }, `${stats.min.toFixed(1)}`,
      ...[0, 0.25, 0.5, 0.75, 1].map((t) => el("i", { style: `background:${heatColour(stats.min + t * (stats.max - stats.min), stats.min, stats.max)}` })),
      `${stats.max.toFixed(1)} µg/m³`);
    const parts = [
      el("p", { class: "heatmap-summary" }, `PM2.5 ${result.phase}: ${stats.min.toFixed(1)}-${stats.max.toFixed(1)} µg/m³ `
        + `(mean ${stats.mean.toFixed(1)}), ${cells.length} cells, map by ${result.survey.method}`),
      legend,
    ];
    if (result.comparison) {
      const c = result.comparison;
      const before = result.mission.spec.compare_with;
      parts.push(el("p", { class: "comparison" }, `against mission ${before}: mean reduction `
        + `${Number(c.mean_reduction_ugm3).toFixed(1)} µg/m³ (${Number(c.mean_reduction_percent).toFixed(1)} %)`));
      const img = el("img", { alt: "before, after and difference" });
      parts.push(img);
      imageUrl(`/dust/comparison.png?before=${before}&after=${result.mission.id}`).then((u) => { img.src = u; })
        .catch((err) => img.replaceWith(el("p", { class: "error" }, err.message)));
    }
    return parts;
  }

  async waterResults(result, geo, layer) {
    L.geoJSON(geo, {
      pointToLayer: (f, latlng) => L.circleMarker(latlng, {
        radius: 8, weight: 1, color: "#222", fillOpacity: 0.9, fillColor: WATER_CLASS_COLOURS[f.properties.class] || "#999",
      }),
      onEachFeature: (f, l) => l.bindTooltip(`site ${f.properties.site}: class ${f.properties.class}, PI ${f.properties.pi}`),
    }).addTo(layer);
    const rows = geo.features.map((f) => el("tr", {}, el("td", {}, `${f.properties.site}`),
      el("td", { style: `color:${WATER_CLASS_COLOURS[f.properties.class]}` }, f.properties.class),
      el("td", {}, `${f.properties.pi}`), el("td", {}, f.properties.mild_pollution ? "mild pollution" : "")));
    const parts = [el("p", {}, `${result.sites_sampled.length} sites sampled (${result.period} period)`
      + (result.sites_missing.length ? `, missing ${result.sites_missing.join(", ")}` : "")),
    el("table", { class: "water-sites" }, el("tr", {}, el("th", {}, "site"), el("th", {}, "class"), el("th", {}, "PI"), el("th", {}, "")), ...rows)];
    if (result.watershed) {
      try {
        const ws = await api(`/watersheds/${encodeURIComponent(result.watershed)}/evaluation`);
        const e = ws.evaluation;
        const counts = Object.entries(e.class_counts).map(([k, n]) => `${k} ${n}`).join(", ");
        parts.unshift(el("p", { class: "watershed" }, `watershed ${ws.watershed} from missions [${ws.missions.join(", ")}]: `
          + `class ${e.overall.class} (${e.overall.status}), PI ${Number(e.overall.pi).toFixed(3)}; `
          + `mean site PI ${Number(e.mean_site_pi).toFixed(3)}; sites per class: ${counts}`
          + (e.mild_pollution_sites.length ? `; mild pollution: ${e.mild_pollution_sites.join(", ")}` : "")));
      } catch (err) {
        parts.unshift(el("p", { class: "error" }, `watershed: ${err.message}`));
      }
    }
    return parts;
  }

  patrolResults(result, geo, layer) {
    L.geoJSON(geo, { style: (f) => ({ color: `hsl(${(f.properties.uav * 67) % 360},70%,40%)`, weight: 2 }) })
      .addTo(layer);
    const cov = result.coverage_percent;
    return [el("p", { class: "coverage" }, `coverage ${Number(cov).toFixed(2)} %, revisit mean `
      + `${Number(result.revisit_mean_s).toFixed(1)} s / max ${Number(result.revisit_max_s).toFixed(1)} s, `
      + `minimum separation ${Number(result.min_separation_m).toFixed(2)} m`)];
  }
}
