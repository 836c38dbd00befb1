"""A small local web page for annotating episodes by hand: keyframes, subtask texts and arrow end points.

``sweet annotate DATASET --task T --out FILE`` serves it on loopback (Starlette, run by uvicorn). The page
shows an episode's frames (a slider), lets a person set each keyframe at the shown frame, edit the subtask
texts (the task spec's by default) and click the gripper's position at each keyframe on the frame (the
arrow's end points); keyframes proposed from the gripper signal are filled in where the proposer can
place them. "Save" validates the episode (increasing keyframes inside the episode, one per subtask,
non-empty texts, points inside the image) and writes the whole file atomically in the
``sweet-annotations/1`` schema, which ``annotations_dir/<task>.json`` then feeds to the graph.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from sweet_pipeline.data.lerobot_io import read_episodes, read_sweet_meta
from sweet_pipeline.data.schema import Episode
from sweet_pipeline.errors import InputError
from sweet_pipeline.keyframes.annotate import EpisodeAnnotation, build_transitions
from sweet_pipeline.keyframes.annotation_io import AnnotationError, load_annotations, save_annotations
from sweet_pipeline.tasks import TaskSpec

PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>sweet annotate</title><style>
body{font-family:sans-serif;margin:1em} #frame{image-rendering:pixelated;width:384px;height:384px;cursor:crosshair;
border:1px solid #888} .row{margin:.4em 0} input[type=text]{width:32em} .kf{font-family:monospace}
#status{font-weight:bold}</style></head><body>
<h1>Annotate <span id="task"></span></h1>
<div class="row">episode <select id="episode"></select> <span id="nframes"></span></div>
<div class="row"><canvas id="frame" width="384" height="384"></canvas></div>
<div class="row">frame <input id="slider" type="range" min="0" value="0" style="width:384px">
 <span id="t" class="kf">0</span></div>
<div id="keyframes"></div>
<div class="row"><button id="save">Save episode</button> <span id="status"></span></div>
<script>
let spec=null, ep=0, n=0, keyframes=[], points=[], pick=null;
const img=new Image(), canvas=document.getElementById('frame'), ctx=canvas.getContext('2d');
const $=id=>document.getElementById(id);
function draw(){ctx.drawImage(img,0,0,384,384);ctx.strokeStyle='#0f0';ctx.lineWidth=2;
 points.forEach((p,m)=>{if(!p)return;const x=p[0]*384,y=p[1]*384;ctx.beginPath();ctx.arc(x,y,6,0,7);ctx.stroke();
 ctx.fillStyle='#0f0';ctx.fillText('k'+m,x+8,y-8);});}
img.onload=draw;
function show(t){$('slider').value=t;$('t').textContent=t;img.src=`/api/episodes/${ep}/frames/${t}.png`;}
function render(){const box=$('keyframes');box.innerHTML='';
 for(let m=0;m<=spec.subtasks.length;m++){const d=document.createElement('div');d.className='row';
  d.innerHTML=`<span class="kf">k${m}: <b id="kf${m}">${keyframes[m]??'-'}</b></span>
   <button id="set${m}">set to shown frame</button> <button id="pt${m}">click gripper</button>
   <span class="kf" id="p${m}">${points[m]?points[m].map(v=>v.toFixed(3)).join(', '):'no point'}</span>`+
   (m>0?` <input type="text" id="text${m}" value="${spec.subtasks[m-1].text}">`:'');
  box.appendChild(d);
  $('set'+m).onclick=()=>{keyframes[m]=+$('slider').value;render();};
  $('pt'+m).onclick=()=>{pick=m;$('status').textContent='click the gripper in k'+m;};}
 draw();}
canvas.onclick=e=>{if(pick===null)return;const r=canvas.getBoundingClientRect();
 points[pick]=[(e.clientX-r.left)/r.width,(e.clientY-r.top)/r.height];pick=null;$('status').textContent='';render();};
async function load(i){ep=i;const info=await (await fetch(`/api/episodes/${i}`)).json();n=info.num_frames;
 keyframes=info.keyframes||[];points=info.points||[];$('slider').max=n-1;$('nframes').textContent=n+' frames';
 render();show(keyframes[0]??0);}
$('slider').oninput=e=>show(+e.target.value);
$('episode').onchange=e=>load(+e.target.value);
$('save').onclick=async()=>{const texts=spec.subtasks.map((_,m)=>$('text'+(m+1)).value);
 const res=await fetch(`/api/episodes/${ep}`,{method:'POST',headers:{'content-type':'application/json'},
  body:JSON.stringify({keyframes,points,texts})});const out=await res.json();
 $('status').textContent=res.ok?`saved: ${out.annotated} episode(s) in ${out.file}`:'refused: '+out.error;};
(async()=>{spec=await (await fetch('/api/spec')).json();$('task').textContent=spec.task;
 spec.episodes.forEach(i=>{const o=document.createElement('option');o.value=i;o.textContent=i;
  $('episode').appendChild(o);});
 load(spec.episodes[0]);})();
</script></body></html>"""


class AnnotationSession:
    """The episodes being annotated, what has been saved, and the validation of one save."""

    def __init__(self, dataset: Path, spec: TaskSpec, out: Path) -> None:
        from sweet_pipeline.errors import reading

        self.dataset, self.spec, self.out = Path(dataset), spec, Path(out)
        with reading(self.dataset, "episode dataset"):
            self.meta = read_sweet_meta(self.dataset)
            self.episodes: dict[int, Episode] = {e.meta["episode_index"]: e for e in read_episodes(self.dataset,
                                                                                                   spec.name)}
        self.size = int(self.meta["image_size"])
        self.saved: dict[int, EpisodeAnnotation] = {}
        if self.out.exists():  # continue a file started earlier
            _, previous = load_annotations(self.out, {i: len(e) for i, e in self.episodes.items()})
            self.saved = {a.episode_index: a for a in previous}

    def episode_info(self, index: int) -> dict:
        episode = self._episode(index)
        if index in self.saved:
            a = self.saved[index]
            points = [a.transitions[0].start_point] + [t.end_point for t in a.transitions]
            return {"num_frames": len(episode), "keyframes": a.keyframe_indices, "points": points}
        try:  # a starting proposal from the gripper signal, where the proposer can place one
            from sweet_pipeline.keyframes.proposer import propose_keyframes

            keyframes = propose_keyframes(self.spec, episode, float(self.meta.get("source_fps") or 20), index)
        except InputError:
            keyframes = []
        return {"num_frames": len(episode), "keyframes": keyframes, "points": []}

    def frame_png(self, index: int, t: int) -> bytes:
        from PIL import Image

        episode = self._episode(index)
        if not 0 <= t < len(episode):
            raise InputError(self.dataset, f"frame {t} outside 0..{len(episode) - 1}", index, "frame")
        buffer = io.BytesIO()
        Image.fromarray(episode.images[t]).save(buffer, format="PNG")
        return buffer.getvalue()

    def save(self, index: int, body: dict) -> dict:
        episode = self._episode(index)
        where = f"{self.out} (episode {index})"
        keyframes, points, texts = body.get("keyframes"), body.get("points"), body.get("texts")
        horizon = self.spec.editing_horizon
        if not (isinstance(keyframes, list) and len(keyframes) == horizon + 1
                and all(isinstance(k, int) and not isinstance(k, bool) for k in keyframes)):
            raise AnnotationError(where, index, "keyframes", f"{horizon + 1} frame indices needed (k0..k{horizon}), "
                                  f"got {keyframes!r}")
        if any(b <= a for a, b in zip(keyframes, keyframes[1:])) or keyframes[0] < 0 or keyframes[-1] >= len(episode):
            raise AnnotationError(where, index, "keyframes", f"{keyframes} must increase inside 0..{len(episode) - 1}")
        if not (isinstance(points, list) and len(points) == horizon + 1 and all(
                isinstance(p, list) and len(p) == 2 and all(isinstance(v, int | float) and 0 <= v <= 1 for v in p)
                for p in points)):
            raise AnnotationError(where, index, "points", f"a gripper point inside the image for each of the "
                                  f"{horizon + 1} keyframes (click it), got {points!r}")
        if not (isinstance(texts, list) and len(texts) == horizon and all(isinstance(t, str) and t.strip()
                                                                           for t in texts)):
            raise AnnotationError(where, index, "texts", f"{horizon} non-empty subtask texts needed")
        track = np.zeros((len(episode), 2))
        track[keyframes] = np.asarray(points, dtype=np.float64)  # only the keyframes' points are read
        annotation = EpisodeAnnotation(task=self.spec.name, episode_index=index, seed=episode.seed,
                                       num_frames=len(episode), source="annotate",
                                       transitions=build_transitions(self.spec, episode, keyframes, track,
                                                                     texts=[t.strip() for t in texts]))
        self.saved[index] = annotation
        save_annotations(self.out, self.spec.name, [self.saved[i] for i in sorted(self.saved)])
        return {"annotated": len(self.saved), "file": str(self.out)}

    def _episode(self, index: int) -> Episode:
        if index not in self.episodes:
            raise InputError(self.dataset, f"no episode {index} (the dataset has {len(self.episodes)})", index)
        return self.episodes[index]


def make_app(session: AnnotationSession):
    """The Starlette app: the page, the task's subtasks, episode frames, saves."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, JSONResponse, Response
    from starlette.routing import Route

    def guarded(handler):
        async def run(request: Request):
            try:
                return await handler(request)
            except (InputError, ValueError) as exc:
                return JSONResponse({"error": str(exc)}, status_code=400)
        return run

    async def page(_request: Request):
        return HTMLResponse(PAGE)

    async def spec(_request: Request):
        return JSONResponse({"task": session.spec.name, "episodes": sorted(session.episodes),
                             "subtasks": [{"text": k.text, "gripper_transition": k.gripper_transition}
                                          for k in session.spec.keyframes]})

    async def episode(request: Request):
        index = int(request.path_params["index"])
        if request.method == "POST":
            try:
                body = json.loads(await request.body())
            except json.JSONDecodeError as exc:
                raise InputError("request", f"not JSON: {exc}") from exc
            return JSONResponse(session.save(index, body if isinstance(body, dict) else {}))
        return JSONResponse(session.episode_info(index))

    async def frame(request: Request):
        png = session.frame_png(int(request.path_params["index"]), int(request.path_params["t"]))
        return Response(png, media_type="image/png")

    return Starlette(routes=[
        Route("/", page), Route("/api/spec", guarded(spec)),
        Route("/api/episodes/{index:int}", guarded(episode), methods=["GET", "POST"]),
        Route("/api/episodes/{index:int}/frames/{t:int}.png", guarded(frame)),
    ])


def serve(session: AnnotationSession, host: str = "127.0.0.1", port: int = 8765) -> None:
    """Serve on ``host:port`` until interrupted (loopback by default: the page writes files)."""
    import uvicorn

    uvicorn.run(make_app(session), host=host, port=port, log_level="warning")
