// Live fleet: the telemetry WebSocket, one canvas marker and heading tick per vehicle, the vehicle
// list, and the commander's hold / RTL / land commands. A frame is applied once per animation frame
// whatever the message rate, and a list row's text is touched only when it changed, so the list
// stays smooth at 250 vehicles.

import { api, telemetryUrl } from "./api.js";
import { offsetLatLng, setOrigin } from "./map.js";

export const TELEMETRY_RATE_HZ = 4;
const STALE_LINK_S = 3;
const HEADING_TICK_PX = 16;

// What the page measured; the console benchmark (bench/bench_console.py) reads it.
export const stats = {
  messages: 0, firstFrameAt: null, latenciesMs: [], framesDrawn: 0, lastFrameVehicles: 0,
};

export function vehicleColour(v) {
  if (!v.healthy || v.last_heard_age_s > STALE_LINK_S) return "#d32f2f";   // unhealthy or link lost
  if (v.battery_remaining != null && v.battery_remaining < 0.25) return "#f9a825";       // battery below 25 %
  if (v.in_air) return "#1565c0";                                            // flying
  if (v.armed) return "#6a1b9a";                                             // armed on the ground
  return "#607d8b";                                                           // idle on the ground
}

function headingDeg(v) {
  const yaw = v.attitude_rad ? v.attitude_rad[2] : 0;
  return ((yaw * 180) / Math.PI + 360) % 360;
}

function batteryText(v) {
  if (v.battery_remaining != null) return `${Math.round(v.battery_remaining * 100)}%`; // a fraction 0..1
  return v.battery_v != null ? `${v.battery_v.toFixed(1)} V` : "-";
}

function healthText(v) {
  if (v.healthy) return v.mission_id ? `mission ${v.mission_id}` : "ok";
  const bad = Object.entries(v.health || {}).filter(([, ok]) => !ok).map(([k]) => k);
  return bad.length ? `unhealthy: ${bad.join(", ")}` : "unhealthy";
}

export class Fleet {
  constructor(view, { mayCommand, onMissions, onAlerts, onLink, confirm, toast }) {
    this.view = view;
    this.mayCommand = mayCommand;
    this.onMissions = onMissions;
    this.onAlerts = onAlerts;
    this.onLink = onLink;
    this.confirm = confirm;
    this.toast = toast;
    this.vehicles = new Map(); // sysid -> {data, marker, tick, row, cells, colour}
    this.selected = new Set();
    this.pending = null;
    this.pendingAt = 0;
    this.list = document.getElementById("vehicle-list");
    this.closed = false;
    this.retryMs = 500;
    document.getElementById("select-all").addEventListener("change", (e) => {
      for (const id of this.vehicles.keys()) this.select(id, e.target.checked);
    });
    document.querySelectorAll("[data-command]").forEach((button) =>
      button.addEventListener("click", () => this.command(button.dataset.command, button.dataset.scope)));
  }

  // early: a socket opened while the page was still asking who the officer is, with the messages
  // it has received meanwhile ({data, receivedAt}); the newest is drawn at once
  connect(early = null) {
    if (early && early.socket.readyState > WebSocket.OPEN) early = null; // closed meanwhile: open anew
    const ws = early ? early.socket : new WebSocket(telemetryUrl(TELEMETRY_RATE_HZ));
    this.ws = ws;
    ws.onopen = () => { this.retryMs = 500; this.onLink(true, "live"); };
    if (early && ws.readyState === WebSocket.OPEN) ws.onopen();
    ws.onmessage = (event, receivedAt = performance.now()) => {
      stats.messages += 1;
      this.pending = JSON.parse(event.data);
      if (!this.pendingAt) this.pendingAt = receivedAt;
      if (!this.frameRequested) {
        this.frameRequested = true;
        requestAnimationFrame(() => this.draw());
      }
    };
    if (early) early.received.forEach((m) => ws.onmessage({ data: m.data }, m.receivedAt));
    ws.onclose = (event) => {
      if (this.closed) return;
      if (event.code === 4401 || event.code === 1008) {
        this.onLink(false, `token refused: ${event.reason || event.code}`, true);
        return;
      }
      this.onLink(false, "reconnecting");
      setTimeout(() => this.connect(), this.retryMs);
      this.retryMs = Math.min(this.retryMs * 2, 5000);
    };
  }

  close() {
    this.closed = true;
    if (this.ws) this.ws.close();
  }

  draw() {
    this.frameRequested = false;
    const frame = this.pending;
    const receivedAt = this.pendingAt;
    this.pending = null;
    this.pendingAt = 0;
    if (!frame) return;
    for (const v of frame.vehicles) this.update(v);
    document.getElementById("fleet-count").textContent = `${frame.vehicles.length} vehicles`;
    this.onMissions(frame.missions);
    if (frame.alerts && frame.alerts.length) this.onAlerts(frame.alerts);
    stats.framesDrawn += 1;
    stats.lastFrameVehicles = frame.vehicles.length;
    // the frame is on screen once the browser has painted it: the next animation frame comes after that paint
    requestAnimationFrame(() => {
      const now = performance.now();
      if (stats.firstFrameAt === null) stats.firstFrameAt = now;
      stats.latenciesMs.push(now - receivedAt);
    });
  }

  update(v) {
    if (v.lat_deg == null || v.lon_deg == null) return;
    let entry = this.vehicles.get(v.sysid);
    if (!entry) entry = this.add(v);
    entry.data = v;
    if (v.home && v.home.lat_deg != null) setOrigin(this.view, v.home.lat_deg, v.home.lon_deg);
    const colour = vehicleColour(v);
    const at = [v.lat_deg, v.lon_deg];
    entry.marker.setLatLng(at);
    const p = this.view.map.latLngToLayerPoint(at);
    const h = (headingDeg(v) * Math.PI) / 180;
    const tip = this.view.map.layerPointToLatLng(
      L.point(p.x + HEADING_TICK_PX * Math.sin(h), p.y - HEADING_TICK_PX * Math.cos(h)));
    entry.tick.setLatLngs([at, tip]);
    if (colour !== entry.colour) {
      entry.colour = colour;
      entry.marker.setStyle({ color: colour, fillColor: colour });
      entry.tick.setStyle({ color: colour });
      entry.cells.dot.style.background = colour;
    }
    const text = {
      mode: v.mode || "-",
      alt: `${(v.relative_alt_m ?? 0).toFixed(1)} m`,
      heading: `${headingDeg(v).toFixed(0)}°`,
      battery: batteryText(v),
      link: `${(v.last_heard_age_s ?? 0).toFixed(1)} s`,
      armed: v.armed ? "armed" : "safe",
      health: healthText(v),
    };
    for (const [key, value] of Object.entries(text)) {
      if (entry.text[key] !== value) {
        entry.text[key] = value;
        entry.cells[key].textContent = value;
      }
    }
  }

  add(v) {
    const marker = L.circleMarker([v.lat_deg, v.lon_deg], {
      radius: 6, weight: 2, fillOpacity: 0.8, renderer: this.view.renderer,
    }).bindTooltip(`vehicle ${v.sysid}`).addTo(this.view.layers.fleet);
    marker.on("click", () => this.select(v.sysid, !this.selected.has(v.sysid)));
    const tick = L.polyline([[v.lat_deg, v.lon_deg], [v.lat_deg, v.lon_deg]], {
      weight: 2, interactive: false, renderer: this.view.renderer,
    }).addTo(this.view.layers.fleet);
    const row = document.createElement("div");
    row.className = "vrow";
    row.setAttribute("role", "listitem");
    row.dataset.sysid = v.sysid;
    const cells = {};
    const box = document.createElement("input");
    box.type = "checkbox";
    box.disabled = !this.mayCommand;
    box.addEventListener("click", (e) => { e.stopPropagation(); this.select(v.sysid, box.checked); });
    row.append(box);
    cells.box = box;
    const id = document.createElement("b");
    id.textContent = v.sysid;
    row.append(id);
    for (const key of ["dot", "mode", "alt", "heading", "battery", "link", "armed", "health"]) {
      const cell = document.createElement("span");
      cell.className = key;
      row.append(cell);
      cells[key] = cell;
    }
    row.addEventListener("click", () => {
      this.view.map.panTo(marker.getLatLng());
      marker.openTooltip();
    });
    // rows stay in sysid order
    const after = [...this.list.children].find((r) => Number(r.dataset.sysid) > v.sysid);
    this.list.insertBefore(row, after || null);
    const entry = { data: v, marker, tick, row, cells, colour: null, text: {} };
    this.vehicles.set(v.sysid, entry);
    return entry;
  }

  select(sysid, on) {
    const entry = this.vehicles.get(sysid);
    if (!entry || !this.mayCommand) return;
    if (on) this.selected.add(sysid); else this.selected.delete(sysid);
    entry.cells.box.checked = on;
    entry.row.classList.toggle("selected", on);
    entry.marker.setStyle({ weight: on ? 4 : 2 });
  }

  async command(action, scope) {
    const ids = scope === "all" ? [...this.vehicles.keys()] : [...this.selected];
    const out = document.getElementById("command-result");
    if (!ids.length) {
      out.textContent = scope === "all" ? "no vehicle is known yet" : "select vehicles first (list or map)";
      return;
    }
    ids.sort((a, b) => a - b);
    const label = { hold: "HOLD", rtl: "RETURN TO LAUNCH", land: "LAND" }[action];
    const ok = await this.confirm(`${label} for ${scope === "all" ? "ALL " : ""}${ids.length} vehicle(s): ${ids.join(", ")}?`);
    if (!ok) return;
    out.textContent = `${action}: sending to ${ids.length} vehicle(s)...`;
    try {
      const result = await api("/fleet/commands", { method: "POST", body: { action, vehicles: ids } });
      const outcomes = Object.entries(result.outcomes);
      const failed = outcomes.filter(([, o]) => !o.ok);
      out.textContent = `${action}: ${outcomes.length - failed.length} of ${outcomes.length} accepted`
        + (failed.length ? `; ${failed.map(([s, o]) => `vehicle ${s}: ${o.error}`).join("; ")}` : "");
    } catch (err) {
      out.textContent = `${action} refused: ${err.message}`;
    }
  }
}
