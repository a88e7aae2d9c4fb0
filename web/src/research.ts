// The researcher's pages: the project dashboard's live charts, the run page, the replay
// player, the reward-bias map, the stitching inspector and the label browser. Each page is a `#view` element
// whose `data-view` names it and whose `data-json` holds what the server knew when it
// rendered; the rest comes from the JSON API and the project's live event stream.
import "uplot/dist/uPlot.min.css";
import { labelsPage } from "./labels";
import { projectPage, runPage } from "./live";
import { mapPage } from "./map";
import { replayPage } from "./replay";
import { stitchPage } from "./stitch";

const view = document.getElementById("view");
if (view) {
  const data = JSON.parse(view.dataset.json ?? "null");
  const projectId = Number(view.dataset.project);
  const pages: Record<string, () => void | Promise<void>> = {
    project: () => projectPage(projectId),
    run: () => runPage(projectId, data),
    replay: () => replayPage(data),
    map: () => mapPage(data),
    stitching: () => stitchPage(data),
    labels: () => labelsPage(projectId),
  };
  Promise.resolve(pages[view.dataset.view ?? ""]?.()).catch((e) => {
    console.error(e);
    const p = document.createElement("p");
    p.className = "error";
    p.textContent = `This view failed: ${e instanceof Error ? e.message : String(e)}`;
    view.prepend(p);
  });
}
