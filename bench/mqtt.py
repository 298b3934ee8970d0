"""Benchmark the MQTT alarm path on loopback: decision->PUBACK latency, broker-outage trials, 50 appliances, one broker.

    python -m bench.mqtt [--trials 100] [--appliances 50] [--events 40] [--json]

1. latency: one appliance publishes alarm events 20 ms apart; decision (entry into `publish()`) -> PUBACK
   of the event, and decision -> receipt by an independent subscriber, p50/p99/max; and how long the
   `publish()` call itself takes (it returns once the event is fsync'd in the outbox; the message is
   already on the wire meanwhile).
2. outages: a persistent subscriber (a carer's phone) and one appliance; each trial raises a burst of events
   while a timer SIGKILLs the broker at a random moment within it, raises more while it is down, restarts it after 0.1-0.4 s and
   waits until everything arrived. Counted: lost, reordered, duplicated events at the subscriber.
3. fleet: N appliances (threads, each with its own paho client and on-disk outbox) publish to one broker;
   decision->PUBACK and decision->subscriber p50/p99, and loss.
Outboxes live on the real disk (/var/tmp), not tmpfs, so fsync costs what it costs on this machine.
Targets: 0 lost/reordered in 100 trials; p99 decision->PUBACK <= 50 ms; fleet p99 <= 200 ms, no loss.
"""

import argparse
import json
import logging
import random
import tempfile
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt

from appliance.config import MqttSettings
from appliance.outputs.mqtt import MqttOutput
from tools.mosquitto import Broker


def pct(values, q):
    if not values:
        return float("nan")
    v = sorted(values)
    return v[min(len(v) - 1, round(q / 100.0 * (len(v) - 1)))]


def ms(values):
    return {"n": len(values), "p50_ms": round(pct(values, 50) * 1e3, 2), "p99_ms": round(pct(values, 99) * 1e3, 2),
            "max_ms": round(max(values) * 1e3, 2) if values else float("nan")}


def wait_until(predicate, timeout):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


class BenchSubscriber:
    """An independent paho subscriber recording (payload dict, receive wall time)."""

    def __init__(self, broker, topic, client_id, persistent=False):
        self.received = []
        self.lock = threading.Lock()
        self.ready = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                                  clean_session=not persistent, protocol=mqtt.MQTTv311)
        self.client.reconnect_delay_set(0.05, 0.3)
        self.topic = topic

        def on_connect(c, u, flags, rc, props):
            if not flags.session_present:
                c.subscribe(topic, qos=1)
            self.ready.set()

        def on_message(c, u, msg):
            now = time.time()
            with self.lock:
                self.received.append((json.loads(msg.payload), now))

        self.client.on_connect = on_connect
        self.client.on_message = on_message
        self.client.on_subscribe = lambda *a: self.ready.set()
        self.client.connect(broker.host, broker.port, keepalive=5)
        self.client.loop_start()
        self.ready.wait(10)
        time.sleep(0.2)

    def items(self):
        with self.lock:
            return list(self.received)

    def close(self):
        self.client.disconnect()
        self.client.loop_stop()


def settings(broker, prefix, **kw):
    return MqttSettings(host=broker.host, port=broker.port, topic_prefix=prefix, discovery=False,
                        heartbeat_s=30.0, reconnect_min_s=0.05, reconnect_max_s=0.5, keepalive_s=10, **kw)


def event(seq, name="alarm"):
    state = {"alarm": "ALARM", "clear": "OK", "warning": "WARNING"}.get(name, "ALARM")
    return {"seq": seq, "t": float(seq), "event": name, "state": state, "kind": "tonic-clonic",
            "confidence": 0.9, "decided_wall": time.time(), "source": "bench"}


def bench_latency(work, n=300, interval=0.02):
    broker = Broker(work / "lat-broker").start()
    sub = BenchSubscriber(broker, "bench/lat/event", "lat-sub")
    out = MqttOutput(settings(broker, "bench/lat"), state_dir=work / "lat-state")
    out.start()
    wait_until(lambda: out.health().ok, 10)
    call = []
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        out.publish(event(i, "alarm" if i % 2 else "clear"))
        call.append(time.perf_counter() - t0)
        time.sleep(interval)
    wait_until(lambda: out.health().pending == 0 and len(sub.items()) >= n, 30)
    puback = list(out.latencies)
    e2e = [recv - p["decided_wall"] for p, recv in sub.items()]
    out.stop()
    sub.close()
    broker.stop()
    return {"decision_to_puback": ms(puback), "decision_to_subscriber": ms(e2e),
            "publish_call_incl_fsync": ms(call)}


def order_stats(seqs, expected):
    unique = []
    seen = set()
    dup = 0
    for s in seqs:
        if s in seen:
            dup += 1
        else:
            seen.add(s)
            unique.append(s)
    reordered = 0
    top = 0
    for s in unique:
        if s < top:
            reordered += 1
        top = max(top, s)
    return {"expected": expected, "received": len(seqs), "lost": len(set(range(1, expected + 1)) - seen),
            "duplicated": dup, "reordered": reordered}


def bench_outages(work, trials=100, seed=7):
    rng = random.Random(seed)
    broker = Broker(work / "out-broker", persistence=True, autosave_interval=0).start()
    sub = BenchSubscriber(broker, "bench/outage/event", "carer-phone", persistent=True)
    broker.save()   # the phone's subscription survives the broker's SIGKILLs; nothing else is saved
    out = MqttOutput(settings(broker, "bench/outage"), state_dir=work / "out-state")
    out.start()
    wait_until(lambda: out.health().ok, 10)
    seq = 0
    downtime, recovery, stuck, unacked_at_kill = [], [], 0, 0
    t_start = time.monotonic()
    for _ in range(trials):
        # The broker dies at a random moment while a burst is going out, so some messages are on the wire
        # without their PUBACK (the case that tests re-sending and ordering).
        killer = threading.Timer(rng.uniform(0.0, 0.03), broker.kill)
        killer.start()
        for _ in range(rng.randint(1, 4)):
            seq += 1
            out.publish(event(seq))
        killer.join()
        unacked_at_kill += bool(out._inflight)     # sent, PUBACK not yet seen when the broker died
        for _ in range(rng.randint(1, 5)):          # raised while it is down
            seq += 1
            out.publish(event(seq, rng.choice(["alarm", "clear", "warning"])))
        down = rng.uniform(0.1, 0.4)
        time.sleep(down)
        t_up = time.monotonic()
        broker.start()
        seq += 1
        out.publish(event(seq, "clear"))
        target = seq
        ok = wait_until(lambda target=target: out.health().pending == 0
                        and any(p["seq"] == target for p, _ in sub.items()), 30)
        stuck += not ok
        downtime.append(down)
        recovery.append(time.monotonic() - t_up)
    time.sleep(0.5)
    stats = order_stats([p["seq"] for p, _ in sub.items()], seq)
    stats.update({"trials": trials, "trials_timed_out": stuck, "trials_with_unacked_at_kill": unacked_at_kill, "outage_s_mean": round(sum(downtime) / trials, 3),
                  "restart_to_all_delivered": ms(recovery), "wall_s": round(time.monotonic() - t_start, 1),
                  "outbox_left": out.health().pending})
    out.stop(timeout=1)
    sub.close()
    broker.stop()
    return stats


def bench_fleet(work, appliances=50, events=40, seed=11):
    broker = Broker(work / "fleet-broker").start()
    sub = BenchSubscriber(broker, "bench/fleet/+/event", "care-home-desk")
    outs = [MqttOutput(settings(broker, f"bench/fleet/room{i:02d}"), state_dir=work / f"fleet-{i:02d}")
            for i in range(appliances)]
    for o in outs:
        o.start()
    connected = wait_until(lambda: all(o.health().ok for o in outs), 30)

    def appliance(i, out):
        rng = random.Random(seed + i)
        for s in range(1, events + 1):
            time.sleep(rng.uniform(0.05, 0.25))
            ev = event(s, "alarm" if s % 2 else "clear")
            ev["room"] = i
            out.publish(ev)

    t0 = time.monotonic()
    threads = [threading.Thread(target=appliance, args=(i, o)) for i, o in enumerate(outs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    drained = wait_until(lambda: all(o.health().pending == 0 for o in outs)
                         and len(sub.items()) >= appliances * events, 60)
    wall = time.monotonic() - t0
    items = sub.items()
    per_room = {}
    for p, _ in items:
        per_room.setdefault(p["room"], []).append(p["seq"])
    lost = reordered = dup = 0
    for i in range(appliances):
        st = order_stats(per_room.get(i, []), events)
        lost += st["lost"]
        reordered += st["reordered"]
        dup += st["duplicated"]
    puback = [x for o in outs for x in o.latencies]
    e2e = [recv - p["decided_wall"] for p, recv in items]
    for o in outs:
        o.stop(timeout=1)
    sub.close()
    broker.stop()
    return {"appliances": appliances, "events_each": events, "all_connected": connected, "drained": drained,
            "events_per_s": round(appliances * events / wall, 1), "lost": lost, "reordered": reordered,
            "duplicated": dup, "decision_to_puback": ms(puback), "decision_to_subscriber": ms(e2e)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--appliances", type=int, default=50)
    ap.add_argument("--events", type=int, default=40, help="events per appliance in the fleet run")
    ap.add_argument("--latency-events", type=int, default=300)
    ap.add_argument("--only", choices=("latency", "outages", "fleet"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    # Outages are the point of this bench: the output's "broker unreachable" warnings would drown the figures.
    logging.basicConfig(level=logging.ERROR)
    results = {}
    with tempfile.TemporaryDirectory(dir="/var/tmp", prefix="nocturne-bench-mqtt-") as d:
        work = Path(d)
        if args.only in (None, "latency"):
            results["latency"] = bench_latency(work, args.latency_events)
        if args.only in (None, "outages"):
            results["outages"] = bench_outages(work, args.trials)
        if args.only in (None, "fleet"):
            results["fleet"] = bench_fleet(work, args.appliances, args.events)
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    if "latency" in results:
        r = results["latency"]
        print("decision -> PUBACK (loopback):                 p50 {p50_ms} ms  p99 {p99_ms} ms  max {max_ms} ms"
              .format(**r["decision_to_puback"]), "(target p99 <= 50 ms)")
        print("decision -> subscriber:                        p50 {p50_ms} ms  p99 {p99_ms} ms  max {max_ms} ms"
              .format(**r["decision_to_subscriber"]))
        print("publish() call (returns when fsync'd):         p50 {p50_ms} ms  p99 {p99_ms} ms"
              .format(**r["publish_call_incl_fsync"]))
    if "outages" in results:
        r = results["outages"]
        print(f"broker outages: {r['trials']} trials, {r['expected']} events: lost {r['lost']}, reordered "
              f"{r['reordered']}, duplicated {r['duplicated']}, timed out {r['trials_timed_out']}, "
              f"{r['trials_with_unacked_at_kill']} trials with messages unacknowledged at the kill "
              f"(target 0 lost, 0 reordered); restart -> all delivered p50 "
              f"{r['restart_to_all_delivered']['p50_ms']} ms p99 {r['restart_to_all_delivered']['p99_ms']} ms")
    if "fleet" in results:
        r = results["fleet"]
        print(f"fleet: {r['appliances']} appliances x {r['events_each']} events ({r['events_per_s']} ev/s): "
              f"lost {r['lost']}, reordered {r['reordered']}, duplicated {r['duplicated']}; decision -> PUBACK "
              f"p50 {r['decision_to_puback']['p50_ms']} ms p99 {r['decision_to_puback']['p99_ms']} ms; "
              f"-> subscriber p99 {r['decision_to_subscriber']['p99_ms']} ms (target p99 <= 200 ms, no loss)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
