// The example gallery: the benchmark cases and the other ready jobs of examples/, bundled at
// build time, plus a contour stack and a triangle soup for the reconstruction nodes.

import d1 from "../../../examples/D1.json";
import d2 from "../../../examples/D2.json";
import d3 from "../../../examples/D3.json";
import d4 from "../../../examples/D4.json";
import d5 from "../../../examples/D5.json";
import d6 from "../../../examples/D6.json";
import d7 from "../../../examples/D7.json";
import tilted from "../../../examples/tilted_cylinder_minus_box.json";
import torus from "../../../examples/torus.json";
import contours from "./gallery/contour_stack.json";
import soup from "./gallery/soup_pyramid.json";

export const GALLERY = [
  { id: "torus", title: "Torus", job: torus },
  { id: "D1", title: "D1 cube union ball", job: d1 },
  { id: "D2", title: "D2 cube minus ball", job: d2 },
  { id: "D3", title: "D3 cube and ball with three bores", job: d3 },
  { id: "D4", title: "D4 twisted ellipsoids", job: d4 },
  { id: "D5", title: "D5 cube minus spiral", job: d5 },
  { id: "D6", title: "D6 three rotated bars", job: d6 },
  { id: "D7", title: "D7 flange", job: d7 },
  { id: "tilted", title: "Tilted cylinder minus box", job: tilted },
  { id: "contours", title: "Contour stack (reconstruction)", job: contours },
  { id: "soup", title: "Triangle soup (reconstruction)", job: soup },
];
