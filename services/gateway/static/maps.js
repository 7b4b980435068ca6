/* Maps: Leaflet with the configured tile layer, or (default) an offline base: land and country borders from
   Natural Earth (world-atlas 1:50m TopoJSON, vendored and served by the gateway), and the gallery itself: city
   outlines (the convex hull of each city's items), gallery points and POIs. No external request. */
(function () {
  "use strict";
  const WORLD_URL = "/static/vendor/world-atlas/countries-50m.json";
  let citiesPromise = null, worldPromise = null;
  function escapeHtml(text) {
    return String(text).replace(/[&<>"']/g, function (c) {
      return {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c];
    });
  }
  function cities() {
    if (!citiesPromise) citiesPromise = VPR.api("/api/v1/cities").then(function (d) { return d.cities || []; });
    return citiesPromise;
  }
  const pointsCache = {};
  function points(box) {
    const key = [box.min_lat, box.min_lng, box.max_lat, box.max_lng].join(",");
    if (!pointsCache[key]) {
      const q = new URLSearchParams({min_lat: box.min_lat, min_lng: box.min_lng, max_lat: box.max_lat,
                                     max_lng: box.max_lng, limit: 5000});
      pointsCache[key] = VPR.api("/api/v1/gallery/points?" + q).then(function (d) { return d.points || []; });
    }
    return pointsCache[key];
  }
  function unionBox(list) {
    const boxes = list.map(function (c) { return c.bbox; }).filter(Boolean);
    if (!boxes.length) return null;
    return {min_lat: Math.min.apply(null, boxes.map(function (b) { return b.min_lat; })),
            min_lng: Math.min.apply(null, boxes.map(function (b) { return b.min_lng; })),
            max_lat: Math.max.apply(null, boxes.map(function (b) { return b.max_lat; })),
            max_lng: Math.max.apply(null, boxes.map(function (b) { return b.max_lng; }))};
  }
  /* world-atlas keeps Russia, Fiji and Antarctica whole across the antimeridian (for spherical projections);
     on Leaflet's flat map an edge from 179.9° to -180° would streak across the world. A ring that crosses it
     twice (or 2k times) is cut at each crossing and every piece closed on itself: each starts and ends on the
     antimeridian. A ring that crosses it once goes round a pole (Antarctica's coast): it is closed along the
     antimeridian and the pole. */
  function cutRing(ring) {
    const open = ring.slice(0, -1), n = open.length, cuts = [];
    for (let i = 0; i < n; i++) if (Math.abs(open[i][0] - open[(i + n - 1) % n][0]) > 180) cuts.push(i);
    if (!cuts.length) return [ring];
    if (cuts.length % 2) {
      const piece = open.slice(cuts[0]).concat(open.slice(0, cuts[0]));
      const first = piece[0], last = piece[piece.length - 1];
      const pole = first[1] < 0 ? -90 : 90, side = last[0] > 0 ? 180 : -180;
      return [piece.concat([[side, last[1]], [side, pole], [-side, pole], [-side, first[1]], first])];
    }
    return cuts.map(function (start, k) {
      const end = cuts[(k + 1) % cuts.length];
      const piece = end > start ? open.slice(start, end) : open.slice(start).concat(open.slice(0, end));
      return piece.concat([piece[0]]);
    });
  }
  function inside(point, ring) {  // ray casting
    let within = false;
    for (let i = 0, j = ring.length - 1; i < ring.length; j = i++) {
      const a = ring[i], b = ring[j];
      if ((a[1] > point[1]) !== (b[1] > point[1]) &&
          point[0] < (b[0] - a[0]) * (point[1] - a[1]) / (b[1] - a[1]) + a[0]) within = !within;
    }
    return within;
  }
  function atPole(ring) {
    return ring.every(function (p) { return Math.abs(p[1]) > 89.9; });
  }
  function cutPolygons(geometry) {
    const polygons = geometry.type === "Polygon" ? [geometry.coordinates] : geometry.coordinates;
    const out = [];
    polygons.forEach(function (rings) {
      // Antarctica's pole is a ring of its own in spherical terms (a hole); on a flat map it is a line
      const holes = rings.slice(1).filter(function (r) { return !atPole(r); });
      const pieces = cutRing(rings[0]);
      if (pieces.length === 1) out.push([pieces[0]].concat(holes));
      else pieces.forEach(function (piece) {  // each hole (Eurasia's Caspian Sea) to the piece around it
        out.push([piece].concat(holes.filter(function (h) { return inside(h[0], piece); })));
      });
    });
    return {type: "MultiPolygon", coordinates: out};
  }
  function cutLines(geometry) {
    const out = [];
    geometry.coordinates.forEach(function (line) {
      let part = [line[0]];
      for (let i = 1; i < line.length; i++) {
        if (Math.abs(line[i][0] - line[i - 1][0]) > 180) { out.push(part); part = []; }
        part.push(line[i]);
      }
      out.push(part);
    });
    return {type: "MultiLineString", coordinates: out.filter(function (l) { return l.length > 1; })};
  }
  /* Land (the countries merged, as world-atlas ships it) and the borders between countries (each shared arc
     once, so no border is stroked twice), decoded once per page however many maps it has. */
  function world() {
    if (!worldPromise) {
      worldPromise = fetch(WORLD_URL, {credentials: "same-origin"}).then(function (r) {
        if (!r.ok) throw new Error(WORLD_URL + ": HTTP " + r.status);
        return r.json();
      }).then(function (topology) {
        const land = topojson.feature(topology, topology.objects.land);
        const polygons = (land.features || [land]).map(function (f) { return cutPolygons(f.geometry).coordinates; });
        const shared = function (a, b) { return a !== b; };  // an arc between two countries, not a coast
        return {land: {type: "MultiPolygon", coordinates: [].concat.apply([], polygons)},
                borders: cutLines(topojson.mesh(topology, topology.objects.countries, shared))};
      });
    }
    return worldPromise;
  }
  function drawWorld(map) {
    // Below the overlay pane (the gallery's layers) and above where tiles would be. SVG, not the map's canvas:
    // two paths, each a DOM node a test or an accessibility tool can see.
    map.createPane("world").style.zIndex = 250;
    const renderer = L.svg({pane: "world"});
    return world().then(function (w) {
      L.geoJSON(w.land, {renderer: renderer, interactive: false,
                         style: {className: "world-land", stroke: true, color: "#8a9aa8", weight: 1,
                                 fillColor: "#f4f2ea", fillOpacity: 1}}).addTo(map);
      L.geoJSON(w.borders, {renderer: renderer, interactive: false,
                            style: {className: "world-borders", color: "#9c8f7c", weight: 1.2, fill: false}})
        .addTo(map);
    }).catch(function (error) {
      // the gallery layers still draw on the plain background; the console says why the base is missing
      console.error("offline map base: " + error.message);
    });
  }
  function outline(c, renderer) {
    // The convex hull of the city's items (a GeoJSON Polygon, or a LineString / Point for degenerate
    // galleries); the bounding box only when the gateway's store does not describe the city.
    const style = {className: "city-outline", color: "#5b6b7f", weight: 1.5, fill: false, dashArray: "4 4"};
    if (c.hull) {
      return L.geoJSON(c.hull, {renderer: renderer, interactive: false, style: style,
                                pointToLayer: function (_, latlng) {
                                  return L.circleMarker(latlng, {renderer: renderer, interactive: false, radius: 6});
                                }});
    }
    const b = c.bbox;
    return L.rectangle([[b.min_lat, b.min_lng], [b.max_lat, b.max_lng]],
                       Object.assign({renderer: renderer, interactive: false}, style));
  }
  function pad(b, metres) {
    const dLat = metres / 111320, dLng = metres / (111320 * Math.cos((b.min_lat + b.max_lat) / 2 * Math.PI / 180));
    return [[b.min_lat - dLat, b.min_lng - dLng], [b.max_lat + dLat, b.max_lng + dLng]];
  }

  function create(element, options) {
    options = options || {};
    const config = VPR.config;
    const map = L.map(element, {preferCanvas: true, zoomControl: true, attributionControl: !!config.tileUrl,
                                keyboard: true});
    map.setView([45.07, 7.68], 13);
    if (config.tileUrl) {
      L.tileLayer(config.tileUrl, {maxZoom: 19, attribution: config.tileAttribution || ""}).addTo(map);
    } else {
      element.classList.add("offline-map");
    }
    const worldReady = config.tileUrl ? Promise.resolve() : drawWorld(map);  // tiles draw land and borders
    const base = L.layerGroup().addTo(map);
    const outlines = L.svg();  // SVG like the world: a handful of paths, visible in the DOM
    const ready = cities().then(function (list) {
      list.forEach(function (c) {
        if (!c.bbox) return;
        const b = c.bbox;
        outline(c, outlines).addTo(base);
        L.marker([b.max_lat, (b.min_lng + b.max_lng) / 2], {interactive: false, keyboard: false,
          icon: L.divIcon({className: "city-label", html: escapeHtml(c.city), iconSize: null})}).addTo(base);
        (c.pois || []).forEach(function (p) {
          L.circleMarker([p.lat, p.lng], {radius: 4, color: "#8a4b00", weight: 1, fillColor: "#f0a030",
                                          fillOpacity: 0.9}).bindTooltip(p.name + " (" + p.kind + ")").addTo(base);
        });
      });
      const box = unionBox(list);
      if (box && !options.noFit) map.fitBounds(pad(box, 200));
      if (box && !config.tileUrl) {
        return points(box).then(function (found) {
          found.forEach(function (p) {
            L.circleMarker([p.lat, p.lng], {radius: 2, stroke: false, fillColor: "#4a5a70", fillOpacity: 0.6,
                                            interactive: false}).addTo(base);
          });
          return list;
        });
      }
      return list;
    });
    return {map: map, ready: ready, world: worldReady, cities: cities};
  }
  function numberIcon(n, cls) {
    return L.divIcon({className: "num-marker " + (cls || ""), html: "<span>" + n + "</span>", iconSize: [24, 24],
                      iconAnchor: [12, 12]});
  }
  window.VPRMap = {create: create, cities: cities, numberIcon: numberIcon};
})();
