// The cutterhead drawing of any head: every cutter at its radius (rings in metres and at every
// track), its life as colour and number, broken cutters crossed out, and the plan on top
// (replace marks, inward arrows).

const SVG_NS = "http://www.w3.org/2000/svg";
const HUB = 60; // drawn radius of the centre: opened up so the central cutters do not overlap
const RIM = 470; // drawn radius of the cutterhead's edge

// Same stops as app/api/routes/pages.py (history chart).
const STOPS = [
  [0.0, [215, 48, 31]],
  [0.25, [252, 141, 89]],
  [0.5, [254, 224, 139]],
  [0.75, [145, 207, 96]],
  [1.0, [26, 152, 80]],
];
export const BROKEN_COLOUR = "#3b0b0b";

export function lifeColour(life) {
  if (!(life > 0)) return BROKEN_COLOUR;
  const v = Math.min(life, 1);
  for (let k = 1; k < STOPS.length; k++) {
    const [hi, cHi] = STOPS[k];
    if (v <= hi) {
      const [lo, cLo] = STOPS[k - 1];
      const f = (v - lo) / (hi - lo);
      const rgb = cLo.map((a, c) => Math.round(a + (cHi[c] - a) * f));
      return `rgb(${rgb.join(",")})`;
    }
  }
  return `rgb(${STOPS[STOPS.length - 1][1].join(",")})`;
}

function el(name, attrs = {}, parent) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

// Cutters sit on a spiral whose angle step is chosen to keep neighbours as far apart as the
// head allows: real heads spread successive tracks around the face for the same reason.
export function layout(n, diameter, spacing) {
  const half = diameter / 2;
  const radii = Array.from({ length: n }, (_, i) => (i + 1) * spacing - spacing / 2);
  const drawn = radii.map((r) => HUB + ((RIM - HUB) * r) / half);
  let best = { step: 137.5, gap: -1 };
  for (let step = 20; step <= 180; step += 0.5) {
    const a = (step * Math.PI) / 180;
    const pts = drawn.map((r, i) => [r * Math.cos(i * a), r * Math.sin(i * a)]);
    let gap = Infinity;
    for (let i = 0; i < n && gap > best.gap; i++) {
      for (let j = i + 1; j < n; j++) {
        const d = Math.hypot(pts[i][0] - pts[j][0], pts[i][1] - pts[j][1]);
        if (d < gap) gap = d;
      }
    }
    if (gap > best.gap) best = { step, gap };
  }
  const a = (best.step * Math.PI) / 180;
  // Index 0 points straight up; the spiral turns clockwise.
  const positions = drawn.map((r, i) => ({
    x: r * Math.sin(i * a),
    y: -r * Math.cos(i * a),
    radius: radii[i],
  }));
  const marker = Math.max(9, Math.min(34, best.gap * 0.42));
  const scale = (r) => HUB + ((RIM - HUB) * r) / half;
  return { positions, marker, scale, half };
}

function arrowPath(from, to, marker) {
  const dx = to.x - from.x;
  const dy = to.y - from.y;
  const len = Math.hypot(dx, dy) || 1;
  const ux = dx / len;
  const uy = dy / len;
  const sx = from.x + ux * marker;
  const sy = from.y + uy * marker;
  const ex = to.x - ux * (marker + 6);
  const ey = to.y - uy * (marker + 6);
  // A slight bend keeps arrows that cross the centre apart from each other.
  const mx = (sx + ex) / 2 - uy * len * 0.12;
  const my = (sy + ey) / 2 + ux * len * 0.12;
  return `M${sx.toFixed(1)},${sy.toFixed(1)} Q${mx.toFixed(1)},${my.toFixed(1)} ${ex.toFixed(1)},${ey.toFixed(1)}`;
}

// targets[i]: -1 leave, i replace, j < i move to j (and a new cutter at i).
export function drawCutterhead(svg, { geometry, life, blocky, targets, selected, showPlan, onSelect }) {
  svg.replaceChildren();
  const { positions, marker, scale, half } = geometry;
  const defs = el("defs", {}, svg);
  const head = el("marker", {
    id: "arrowhead", viewBox: "0 0 10 10", refX: "2", refY: "5",
    markerWidth: "5", markerHeight: "5", orient: "auto-start-reverse",
  }, defs);
  el("path", { d: "M0,0 L10,5 L0,10 z", fill: "#1d4ed8" }, head);

  el("circle", { cx: 0, cy: 0, r: RIM + 18, class: "head-face" }, svg);
  for (let m = 1; m <= Math.floor(half + 1e-9); m++) {
    el("circle", { cx: 0, cy: 0, r: scale(m), class: "ring" }, svg);
    const label = el("text", { x: 6, y: -scale(m) - 4, class: "ring-label" }, svg);
    label.textContent = `${m} m`;
  }
  // A faint ring at each track's radius, whatever the head: a cutter sits on its track.
  const tracks = el("g", { class: "tracks" }, svg);
  for (const radius of new Set(positions.map((p) => p.radius))) {
    el("circle", { cx: 0, cy: 0, r: scale(radius), class: "track" }, tracks);
  }
  el("circle", { cx: 0, cy: 0, r: HUB, class: "hub" }, svg);

  const blockySet = new Set(blocky);
  const cutters = el("g", { class: "cutters" }, svg);
  positions.forEach((p, i) => {
    const value = life[i];
    const target = targets[i];
    const g = el("g", {
      class: "cutter", "data-index": i, tabindex: 0, role: "button",
      "data-life": value.toFixed(3), "data-target": target,
    }, cutters);
    const t = el("title", {}, g);
    const action = target === -1 ? "leave" : target === i ? "replace" : `move to ${target}`;
    t.textContent = `Cutter ${i}, r = ${p.radius.toFixed(2)} m, life ${value.toFixed(2)}; plan: ${action}`;
    if (blockySet.has(i)) {
      el("circle", { cx: p.x, cy: p.y, r: marker + 7, class: "blocky-ring" }, g);
    }
    el("circle", { cx: p.x, cy: p.y, r: marker, fill: lifeColour(value), class: "cutter-body" }, g);
    if (value > 0) {
      const text = el("text", {
        x: p.x, y: p.y, class: "cutter-life", "font-size": (marker * 0.78).toFixed(1),
        fill: value >= 0.12 && value < 0.88 ? "#111" : "#fff",
      }, g);
      // "<1" rather than "0": a nearly worn cutter must not read as a broken one.
      text.textContent = value < 0.005 ? "<1" : String(Math.round(value * 100));
    } else {
      const k = marker * 0.5;
      el("path", {
        d: `M${p.x - k},${p.y - k} L${p.x + k},${p.y + k} M${p.x + k},${p.y - k} L${p.x - k},${p.y + k}`,
        class: "broken-cross",
      }, g);
    }
    if (showPlan && target === i) {
      el("circle", { cx: p.x, cy: p.y, r: marker + 3, class: "replace-ring" }, g);
      const bx = p.x + marker * 0.8;
      const by = p.y - marker * 0.8;
      el("circle", { cx: bx, cy: by, r: marker * 0.42, class: "badge" }, g);
      const r = el("text", { x: bx, y: by, class: "badge-text", "font-size": (marker * 0.5).toFixed(1) }, g);
      r.textContent = "R";
    } else if (showPlan && target >= 0 && target < i) {
      el("circle", { cx: p.x, cy: p.y, r: marker + 3, class: "move-ring" }, g);
    }
    if (i === selected) el("circle", { cx: p.x, cy: p.y, r: marker + 10, class: "selected-ring" }, g);
    const choose = () => onSelect(i);
    g.addEventListener("click", choose);
    g.addEventListener("keydown", (ev) => {
      if (ev.key === "Enter" || ev.key === " ") {
        ev.preventDefault();
        choose();
      }
    });
  });

  if (showPlan) {
    const arrows = el("g", { class: "arrows" }, svg);
    targets.forEach((target, i) => {
      if (target >= 0 && target < i) {
        el("path", {
          d: arrowPath(positions[i], positions[target], marker),
          class: "move-arrow", "marker-end": "url(#arrowhead)",
          "data-from": i, "data-to": target,
        }, arrows);
      }
    });
  }
}
