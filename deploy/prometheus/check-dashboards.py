#!/usr/bin/env python3
"""Evaluates every PromQL expression of roved's dashboards against a live
Prometheus: the console templates' (Go raw strings and data-expr
attributes in deploy/prometheus/consoles/) and the Grafana dashboard's
(every target's expr in deploy/grafana/dashboards/). Each must return at
least one series. Also fetches each console page from that Prometheus and
fails if it does not render.

Usage: check-dashboards.py PROMETHEUS_URL [--wait SECONDS]
Exit 0 when every expression returns data (retrying for up to --wait
seconds), 1 otherwise, naming the expressions that returned nothing.
"""
import glob, html, json, os, re, sys, time, urllib.parse, urllib.request

root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def expressions():
    found = []
    for path in sorted(glob.glob(os.path.join(root, "prometheus/consoles/*.html"))):
        text = open(path).read()
        for action in re.findall(r"\{\{(.*?)\}\}", text, re.S):
            found += [(path, e) for e in re.findall(r"`([^`]*)`", action)]
        found += [(path, html.unescape(e)) for e in re.findall(r"data-expr='([^']*)'", text)]
    for path in sorted(glob.glob(os.path.join(root, "grafana/dashboards/*.json"))):
        for panel in json.load(open(path))["panels"]:
            found += [(path, t["expr"]) for t in panel.get("targets", [])]
    return found


def series(prom, expr):
    url = prom + "/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        body = json.load(r)
    if body["status"] != "success":
        raise RuntimeError(body.get("error"))
    return len(body["data"]["result"]) if body["data"]["resultType"] == "vector" else 1


def consoles_render(prom):
    bad = []
    for path in sorted(glob.glob(os.path.join(root, "prometheus/consoles/*.html"))):
        url = f"{prom}/consoles/{os.path.basename(path)}"
        try:
            with urllib.request.urlopen(url, timeout=10) as r:
                page = r.read().decode()
            if "error executing template" in page or 'class="graph"' not in page:
                bad.append(f"{url}: {page[:300]}")
        except Exception as e:  # an HTTP error names the template's fault
            bad.append(f"{url}: {e}")
    return bad


def main():
    prom, wait = sys.argv[1].rstrip("/"), 0.0
    if "--wait" in sys.argv:
        wait = float(sys.argv[sys.argv.index("--wait") + 1])
    exprs = expressions()
    if not exprs:
        sys.exit("check-dashboards: no expressions found")
    deadline = time.time() + wait
    while True:
        empty = []
        for path, e in exprs:
            try:
                if series(prom, e) == 0:
                    empty.append((path, e, "no data"))
            except Exception as err:
                empty.append((path, e, f"query failed: {err}"))
        pages = consoles_render(prom)
        if (not empty and not pages) or time.time() >= deadline:
            break
        time.sleep(5)
    for path, e, why in empty:
        print(f"check-dashboards: {os.path.relpath(path, root)}: {why}: {e}", file=sys.stderr)
    for p in pages:
        print(f"check-dashboards: console does not render: {p}", file=sys.stderr)
    print(f"check-dashboards: {len(exprs) - len(empty)} of {len(exprs)} expressions return data; {len(pages)} console pages fail")
    sys.exit(1 if empty or pages else 0)


if __name__ == "__main__":
    main()
