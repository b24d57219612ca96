import time, statistics, os, rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.event_handler import PublisherEventCallbacks
from std_msgs.msg import String
from diagnostic_msgs.msg import DiagnosticArray
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]="LOCALHOST"
rclpy.init(domain_id=93)
ex = SingleThreadedExecutor()
nodes = {}
for name, cb in (("default", None), ("none", PublisherEventCallbacks(use_default_callbacks=False)), ("nopub", "skip")):
    n = Node("wt_"+name)
    n.create_subscription(String, "wt_"+name, lambda m: None, 10)
    pub = n.create_publisher(String, "wt_"+name, 10)
    if cb != "skip":
        n.create_publisher(DiagnosticArray, "/diag_"+name, 10, event_callbacks=cb)
    nodes[name] = (n, pub)
time.sleep(1)
msg = String(data="x")
res = {k: [] for k in nodes}
for r in range(20):
    for name in (list(nodes) if r % 2 else list(reversed(nodes))):
        n, pub = nodes[name]
        ex.add_node(n)
        t = time.thread_time()
        for _ in range(1000):
            pub.publish(msg); ex.spin_once()
        res[name].append((time.thread_time() - t) * 1e3)
        ex.remove_node(n)
print({k: round(statistics.median(v), 1) for k, v in res.items()})
print("default - none", statistics.median(a - b for a, b in zip(res["default"], res["none"])), "none - nopub", statistics.median(a - b for a, b in zip(res["none"], res["nopub"])))
