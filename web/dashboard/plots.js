// The dashboard's strip charts: a window of the last PLOT_WINDOW_S seconds of a few series, drawn
// on a canvas when new samples came (app.js makes one per chart and feeds it the state stream).
// Loaded before app.js, which uses Plot and formatNumber.

const PLOT_WINDOW_S = 20;

class Plot {
  constructor(canvas, series) {
    this.canvas = canvas;
    this.series = series; // [{label, color}]
    this.times = [];
    this.values = series.map(() => []);
    this.dirty = true;
    this.canvas.dataset.samples = "0";
  }

  clear() {
    this.times = [];
    this.values = this.series.map(() => []);
    this.canvas.dataset.samples = "0";
    this.dirty = true;
  }

  push(time, values) {
    if (this.times.length && time < this.times[this.times.length - 1]) this.clear(); // restarted
    this.times.push(time);
    values.forEach((value, i) => this.values[i].push(value));
    while (this.times.length && this.times[0] < time - PLOT_WINDOW_S) {
      this.times.shift();
      this.values.forEach((column) => column.shift());
    }
    this.canvas.dataset.samples = String(Number(this.canvas.dataset.samples) + 1);
    this.dirty = true;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const ratio = window.devicePixelRatio || 1;
    const width = this.canvas.clientWidth;
    const height = this.canvas.clientHeight;
    if (!width || !height) return;
    this.canvas.width = width * ratio;
    this.canvas.height = height * ratio;
    const context = this.canvas.getContext("2d");
    context.setTransform(ratio, 0, 0, ratio, 0, 0);
    context.clearRect(0, 0, width, height);
    const left = 48;
    const bottom = height - 16;
    const finite = this.values.flat().filter((v) => v !== null && Number.isFinite(v));
    let low = finite.length ? Math.min(...finite) : 0;
    let high = finite.length ? Math.max(...finite) : 1;
    // At least 5 % of the values' magnitude: a nearly constant series (a full tank) draws as a
    // flat line, not as rounding noise blown up to the whole height.
    const span = Math.max(0.05 * Math.max(Math.abs(high), Math.abs(low)), 1e-3);
    if (high - low < span) {
      const middle = (high + low) / 2;
      high = middle + span / 2;
      low = middle - span / 2;
    }
    const end = this.times.length ? this.times[this.times.length - 1] : PLOT_WINDOW_S;
    const start = end - PLOT_WINDOW_S;
    const x = (t) => left + ((t - start) / PLOT_WINDOW_S) * (width - left - 4);
    const y = (v) => bottom - ((v - low) / (high - low)) * (bottom - 6);
    context.strokeStyle = "#d9d9d4";
    context.fillStyle = "#6b6b66";
    context.font = "10px system-ui, sans-serif";
    context.beginPath();
    context.moveTo(left, 4);
    context.lineTo(left, bottom);
    context.lineTo(width - 4, bottom);
    context.stroke();
    context.fillText(formatNumber(high), 2, 12);
    context.fillText(formatNumber(low), 2, bottom);
    context.fillText(`${formatNumber(end)} s`, width - 48, height - 3);
    let legendX = left + 6;
    this.series.forEach((series, i) => {
      context.strokeStyle = series.color;
      context.lineWidth = 1.5;
      context.beginPath();
      let drawing = false;
      this.times.forEach((t, k) => {
        const v = this.values[i][k];
        if (v === null || !Number.isFinite(v)) {
          drawing = false;
          return;
        }
        if (drawing) context.lineTo(x(t), y(v));
        else context.moveTo(x(t), y(v));
        drawing = true;
      });
      context.stroke();
      context.fillStyle = series.color;
      // Each label after the last one's own width: fixed slots cut the fourth ("residu").
      context.fillText(series.label, legendX, 12);
      legendX += context.measureText(series.label).width + 10;
    });
  }
}

function formatNumber(value) {
  if (value === null || value === undefined || !Number.isFinite(value)) return "–";
  const magnitude = Math.abs(value);
  if (magnitude !== 0 && (magnitude < 1e-3 || magnitude >= 1e4)) return value.toExponential(2);
  return value.toFixed(magnitude < 1 ? 4 : 2);
}
