// The dihedral angle histogram on a plain 2-D canvas: the report's 1-degree bins over 0-180,
// linear or log count scale, the mesh's minimum and maximum angle marked.

const PAD = { left: 46, right: 12, top: 14, bottom: 34 };

export function drawHistogram(canvas, report, { log = false } = {}) {
  const bins = report.dihedral_histogram || [];
  const dpr = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || canvas.width;
  const cssH = Math.round((cssW * 220) / 640);
  canvas.width = Math.round(cssW * dpr);
  canvas.height = Math.round(cssH * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, cssW, cssH);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, cssW, cssH);

  const w = cssW - PAD.left - PAD.right;
  const h = cssH - PAD.top - PAD.bottom;
  const n = bins.length || 180;
  const degPerBin = 180 / n;
  const peak = Math.max(1, ...bins);
  const scale = log ? (c) => (c > 0 ? Math.log10(c + 1) / Math.log10(peak + 1) : 0) : (c) => c / peak;
  const x = (deg) => PAD.left + (deg / 180) * w;

  ctx.fillStyle = "#0b5cad";
  bins.forEach((count, i) => {
    if (!count) return;
    const bh = Math.max(1, scale(count) * h);
    ctx.fillRect(x(i * degPerBin), PAD.top + h - bh, Math.max(1, (w / n) - 0.5), bh);
  });

  ctx.strokeStyle = "#1b1f24";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.moveTo(PAD.left, PAD.top);
  ctx.lineTo(PAD.left, PAD.top + h);
  ctx.lineTo(PAD.left + w, PAD.top + h);
  ctx.stroke();

  ctx.fillStyle = "#1b1f24";
  ctx.font = "12px system-ui, sans-serif";
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (let deg = 0; deg <= 180; deg += 30) {
    ctx.fillText(String(deg), x(deg), PAD.top + h + 4);
  }
  ctx.fillText("dihedral angle (degrees)", PAD.left + w / 2, PAD.top + h + 18);
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  const ticks = log ? logTicks(peak) : [0, Math.round(peak / 2), peak];
  for (const t of ticks) {
    const y = PAD.top + h - scale(t) * h;
    ctx.fillText(String(t), PAD.left - 5, y);
  }

  marker(ctx, x(report.dihedral_min_deg), PAD.top, h, `min ${fmt(report.dihedral_min_deg)}°`, "left");
  marker(ctx, x(report.dihedral_max_deg), PAD.top, h, `max ${fmt(report.dihedral_max_deg)}°`, "right");
  canvas.dataset.drawn = String(bins.reduce((a, b) => a + b, 0));
  canvas.dataset.scale = log ? "log" : "linear";
}

function logTicks(peak) {
  const out = [0];
  for (let t = 1; t <= peak; t *= 10) out.push(t);
  return out;
}

function marker(ctx, px, top, h, text, side) {
  if (!Number.isFinite(px)) return;
  ctx.save();
  ctx.strokeStyle = "#a4161a";
  ctx.setLineDash([4, 3]);
  ctx.beginPath();
  ctx.moveTo(px, top);
  ctx.lineTo(px, top + h);
  ctx.stroke();
  ctx.fillStyle = "#a4161a";
  ctx.textBaseline = "top";
  ctx.textAlign = side === "left" ? "left" : "right";
  ctx.fillText(text, side === "left" ? px + 3 : px - 3, top + 2);
  ctx.restore();
}

function fmt(v) {
  return Number.isFinite(v) ? v.toFixed(1) : "?";
}
