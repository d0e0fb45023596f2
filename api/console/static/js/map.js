// The map: an offline base drawn from what the service knows (obstacles, geofence, a metric grid
// around the fleet frame's origin), an optional XYZ tile layer (`serve --tiles URL`), the mission
// geometry layer and the drawing tool the mission form uses.

import { api } from "./api.js";

const GRID_STEP_M = 100;
const GRID_HALF_SPAN_M = 1500;
const M_PER_DEG_LAT = 111320;

// Metres north/east of a point -> lat/lon. A flat-earth step is exact enough to draw a grid and a
// heading tick; nothing the service plans goes through it.
export function offsetLatLng(lat, lon, northM, eastM) {
  return [lat + northM / M_PER_DEG_LAT, lon + eastM / (M_PER_DEG_LAT * Math.cos((lat * Math.PI) / 180))];
}

export function createMap(element) {
  const renderer = L.canvas({ padding: 0.3 });
  const map = L.map(element, { preferCanvas: true, renderer, zoomSnap: 0.5, attributionControl: true })
    .setView([0, 0], 2);  // until the service tells the fleet frame's origin
  L.control.scale({ metric: true, imperial: false }).addTo(map);
  const layers = {
    grid: L.layerGroup().addTo(map),
    known: L.layerGroup().addTo(map),      // obstacles and geofence
    missions: L.layerGroup().addTo(map),   // areas, routes and sites of the shown missions
    results: L.layerGroup().addTo(map),    // heat map, water classes, patrol tracks
    drawing: L.layerGroup().addTo(map),
    fleet: L.layerGroup().addTo(map),
  };
  const control = L.control.layers({}, {
    "metric grid": layers.grid, "obstacles and geofence": layers.known, "missions": layers.missions,
    "results": layers.results, "vehicles": layers.fleet,
  }, { collapsed: true }).addTo(map);
  return { map, renderer, layers, control, origin: null };
}

export async function loadBase(view) {
  const base = await api("/console/map");
  if (base.tiles_url) {
    const tiles = L.tileLayer(base.tiles_url, { maxZoom: 20, attribution: "tiles: --tiles" });
    tiles.addTo(view.map).bringToBack();
    view.control.addBaseLayer(tiles, "tiles");
  }
  L.geoJSON(base.obstacles, {
    pointToLayer: (feature, latlng) => L.circle(latlng, {
      radius: Number(feature.properties?.radius_m) || 5, color: "#6d4c41", weight: 1, fillOpacity: 0.35,
      renderer: view.renderer,
    }),
    style: { color: "#6d4c41", weight: 1, fillOpacity: 0.35 },
    onEachFeature: (feature, layer) => layer.bindTooltip(obstacleLabel(feature.properties || {})),
  }).addTo(view.layers.known);
  if (base.geofence) {
    L.geoJSON(base.geofence, { style: { color: "#c62828", weight: 2, dashArray: "6 4", fill: false } })
      .bindTooltip("geofence").addTo(view.layers.known);
  }
  if (base.origin) setOrigin(view, base.origin.lat_deg, base.origin.lon_deg);
  return base;
}

function obstacleLabel(p) {
  const parts = [p.name || "obstacle"];
  if (p.radius_m) parts.push(`r ${p.radius_m} m`);
  if (p.height_m) parts.push(`h ${p.height_m} m`);
  return parts.join(", ");
}

// The metric grid around the fleet frame's origin (the lowest vehicle's home), every 100 m.
export function setOrigin(view, lat, lon) {
  if (view.origin || !Number.isFinite(lat) || !Number.isFinite(lon)) return;
  view.origin = [lat, lon];
  const style = { color: "#90a4ae", weight: 0.6, opacity: 0.7, interactive: false, renderer: view.renderer };
  for (let d = -GRID_HALF_SPAN_M; d <= GRID_HALF_SPAN_M; d += GRID_STEP_M) {
    const heavy = d === 0 ? { weight: 1.4, color: "#546e7a" } : {};
    L.polyline([offsetLatLng(lat, lon, d, -GRID_HALF_SPAN_M), offsetLatLng(lat, lon, d, GRID_HALF_SPAN_M)],
      { ...style, ...heavy }).addTo(view.layers.grid);
    L.polyline([offsetLatLng(lat, lon, -GRID_HALF_SPAN_M, d), offsetLatLng(lat, lon, GRID_HALF_SPAN_M, d)],
      { ...style, ...heavy }).addTo(view.layers.grid);
  }
  view.map.setView([lat, lon], 17);
}

// Drawing: click the map to add vertices (area, route) or sites; Finish ends it. The result is
// GeoJSON in lon/lat, as the API takes it.
export class DrawTool {
  constructor(view, onChange) {
    this.view = view;
    this.onChange = onChange;
    this.mode = null;
    this.kind = null;
    this.points = [];
    view.map.on("click", (e) => this.add(e.latlng));
  }

  start(kind) {
    this.clear();
    this.kind = kind;
    this.mode = kind;
    this.view.map.doubleClickZoom.disable();
    this.onChange(this);
  }

  add(latlng) {
    if (!this.mode) return;
    this.points.push([latlng.lat, latlng.lng]);
    this.redraw();
    this.onChange(this);
  }

  finish() {
    this.mode = null;
    this.view.map.doubleClickZoom.enable();
    this.redraw();
    this.onChange(this);
  }

  clear() {
    this.mode = null;
    this.kind = null;
    this.points = [];
    this.view.layers.drawing.clearLayers();
    this.onChange(this);
  }

  redraw() {
    const layer = this.view.layers.drawing;
    layer.clearLayers();
    const style = { color: "#ff6f00", weight: 2, renderer: this.view.renderer };
    if (this.kind === "sites") {
      this.points.forEach((p, i) => L.circleMarker(p, { ...style, radius: 6 }).bindTooltip(`site ${i + 1}`)
        .addTo(layer));
    } else if (this.kind === "area" && this.points.length >= 3 && !this.mode) {
      L.polygon(this.points, { ...style, fillOpacity: 0.15 }).addTo(layer);
    } else if (this.points.length) {
      L.polyline(this.points, { ...style, dashArray: this.mode ? "4 4" : null }).addTo(layer);
      this.points.forEach((p) => L.circleMarker(p, { ...style, radius: 3 }).addTo(layer));
    }
  }

  describe() {
    const n = this.points.length;
    if (!this.kind) return "nothing drawn";
    const what = { area: "area vertices", route: "route points", sites: "sites" }[this.kind];
    return `${n} ${what}${this.mode ? " (click the map; Finish when done)" : ""}`;
  }

  // GeoJSON of what is drawn, or an error message
  geometry() {
    const lonlat = this.points.map(([lat, lon]) => [lon, lat]);
    if (this.kind === "area") {
      if (lonlat.length < 3) return { error: "draw an area of at least 3 vertices" };
      return { geometry: { type: "Polygon", coordinates: [[...lonlat, lonlat[0]]] } };
    }
    if (this.kind === "route") {
      if (lonlat.length < 2) return { error: "draw a route of at least 2 points" };
      return { geometry: { type: "LineString", coordinates: lonlat } };
    }
    if (this.kind === "sites") {
      if (!lonlat.length) return { error: "click at least one site" };
      return { geometry: sitesCollection(lonlat.map((c, i) => ({ id: i + 1, lon: c[0], lat: c[1] }))) };
    }
    return { error: "draw the mission's geometry on the map first" };
  }
}

export function sitesCollection(sites) {
  return {
    type: "FeatureCollection",
    features: sites.map((s) => ({
      type: "Feature", geometry: { type: "Point", coordinates: [s.lon, s.lat] }, properties: { id: s.id },
    })),
  };
}

// "id,lat,lon" (header required; latitude/longitude/lng accepted) -> [{id, lat, lon}] or throws
export function parseSitesCsv(text) {
  const lines = text.split(/\r?\n/).map((l) => l.trim()).filter((l) => l && !l.startsWith("#"));
  if (lines.length < 2) throw new Error("the CSV needs a header (id,lat,lon) and at least one site");
  const header = lines[0].toLowerCase().split(",").map((h) => h.trim());
  const col = (...names) => header.findIndex((h) => names.includes(h));
  const [iid, ilat, ilon] = [col("id", "site"), col("lat", "latitude"), col("lon", "lng", "longitude")];
  if (ilat < 0 || ilon < 0) throw new Error(`the CSV header must name lat and lon columns (got: ${lines[0]})`);
  return lines.slice(1).map((line, k) => {
    const cells = line.split(",").map((c) => c.trim());
    const lat = Number(cells[ilat]);
    const lon = Number(cells[ilon]);
    const id = iid >= 0 ? Number(cells[iid]) : k + 1;
    if (!Number.isFinite(lat) || !Number.isFinite(lon) || !Number.isInteger(id)) {
      throw new Error(`CSV line ${k + 2}: expected an integer id and numeric lat, lon (got: ${line})`);
    }
    return { id, lat, lon };
  });
}
