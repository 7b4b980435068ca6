/* Maps: Leaflet with the configured tile layer, or (default) an offline base drawn from the gallery itself:
   city outlines (bounding boxes), gallery points and POIs, on a plain background. No external request. */
(function () {
  "use strict";
  let citiesPromise = null;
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
    const base = L.layerGroup().addTo(map);
    const ready = cities().then(function (list) {
      list.forEach(function (c) {
        if (!c.bbox) return;
        const b = c.bbox;
        L.rectangle([[b.min_lat, b.min_lng], [b.max_lat, b.max_lng]],
                    {color: "#5b6b7f", weight: 1.5, fill: false, dashArray: "4 4", interactive: false}).addTo(base);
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
    return {map: map, ready: ready, cities: cities};
  }
  function numberIcon(n, cls) {
    return L.divIcon({className: "num-marker " + (cls || ""), html: "<span>" + n + "</span>", iconSize: [24, 24],
                      iconAnchor: [12, 12]});
  }
  window.VPRMap = {create: create, cities: cities, numberIcon: numberIcon};
})();
