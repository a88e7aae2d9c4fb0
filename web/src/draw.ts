// Drawing frames: the few vector shapes of preflab's Frame (world units, y up) on a canvas.
// The annotator page, the replay player, the bias map and the stitching inspector all draw
// with these, so an episode looks the same everywhere.

export type Vec2 = [number, number];
export type Shape =
  | { kind: "line"; from: Vec2; to: Vec2; width: number; color: string }
  | { kind: "circle"; center: Vec2; radius: number; color: string }
  | { kind: "capsule"; from: Vec2; to: Vec2; radius: number; color: string }
  | { kind: "polygon"; points: Vec2[]; color: string }
  | { kind: "polyline"; points: Vec2[]; width: number; color: string }
  | { kind: "image"; at: Vec2; size: Vec2; png: string };

// Decoded pictures by data URL (an environment drawn by its own renderer sends one per
// frame), kept while they are in use: at most this many.
const PICTURES = 2048;
const pictures = new Map<string, HTMLImageElement>();

/** The decoded picture of `url` (decoding starts on first sight; `null` until it is done). */
function picture(url: string): HTMLImageElement | null {
  let img = pictures.get(url);
  if (!img) {
    img = new Image();
    img.src = url;
    pictures.set(url, img);
    if (pictures.size > PICTURES) pictures.delete(pictures.keys().next().value as string);
  }
  return img.complete && img.naturalWidth > 0 ? img : null;
}

/** Starts decoding every picture among `frames`' shapes, so playback finds them ready. */
export function preload(frames: Shape[][]) {
  for (const f of frames) for (const s of f) if (s.kind === "image") picture(s.png);
}

/** The world-to-canvas transform of `view` ([x0, y0, x1, y1]) fitted into a w × h canvas. */
export function fit(view: [number, number, number, number], w: number, h: number) {
  const [x0, y0, x1, y1] = view;
  const scale = Math.min(w / (x1 - x0), h / (y1 - y0));
  const ox = (w - scale * (x1 - x0)) / 2;
  const oy = (h - scale * (y1 - y0)) / 2;
  return {
    scale,
    // canvas = (ox + scale (x - x0), h - oy - scale (y - y0))
    apply(ctx: CanvasRenderingContext2D) {
      ctx.setTransform(scale, 0, 0, -scale, ox - scale * x0, h - oy + scale * y0);
    },
    toCanvas(x: number, y: number): Vec2 {
      return [ox + scale * (x - x0), h - oy - scale * (y - y0)];
    },
  };
}

/** Clears `canvas` and draws `background`, then `shapes`, in the world box `view`. */
export function drawScene(
  canvas: HTMLCanvasElement,
  view: [number, number, number, number],
  background: Shape[],
  shapes: Shape[],
) {
  const ctx = canvas.getContext("2d");
  if (!ctx) return;
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  fit(view, canvas.width, canvas.height).apply(ctx);
  for (const s of background) shape(ctx, s);
  for (const s of shapes) shape(ctx, s);
}

/** Draws one shape in the current transform. */
export function shape(ctx: CanvasRenderingContext2D, s: Shape) {
  if (s.kind !== "image") {
    ctx.fillStyle = s.color;
    ctx.strokeStyle = s.color;
  }
  ctx.lineCap = "round";
  ctx.lineJoin = "round";
  switch (s.kind) {
    case "line":
      ctx.lineWidth = s.width;
      ctx.beginPath();
      ctx.moveTo(...s.from);
      ctx.lineTo(...s.to);
      ctx.stroke();
      break;
    case "circle":
      ctx.beginPath();
      ctx.arc(s.center[0], s.center[1], s.radius, 0, 2 * Math.PI);
      ctx.fill();
      break;
    case "capsule":
      ctx.lineWidth = 2 * s.radius;
      ctx.beginPath();
      ctx.moveTo(...s.from);
      ctx.lineTo(...s.to);
      ctx.stroke();
      break;
    case "polygon":
      if (s.points.length < 3) break;
      ctx.beginPath();
      ctx.moveTo(...s.points[0]);
      for (const p of s.points.slice(1)) ctx.lineTo(...p);
      ctx.closePath();
      ctx.fill();
      break;
    case "polyline":
      if (s.points.length < 2) break;
      ctx.lineWidth = s.width;
      ctx.beginPath();
      ctx.moveTo(...s.points[0]);
      for (const p of s.points.slice(1)) ctx.lineTo(...p);
      ctx.stroke();
      break;
    case "image": {
      const img = picture(s.png);
      if (!img) break;
      // The world's y points up, the picture's rows down.
      ctx.save();
      ctx.translate(s.at[0], s.at[1] + s.size[1]);
      ctx.scale(1, -1);
      ctx.drawImage(img, 0, 0, s.size[0], s.size[1]);
      ctx.restore();
      break;
    }
  }
}

