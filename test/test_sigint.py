"""Ctrl-C in a node's main (rodyn_ros.nodes.sigint): the first one while rclpy runs is rclpy's orderly shutdown
(spin raises ExternalShutdownException, no KeyboardInterrupt anywhere), a second one raises KeyboardInterrupt,
and so does one before rclpy.init. Each case runs in a fresh interpreter: signals go to the whole process."""
import subprocess
import sys
import textwrap

PRELUDE = textwrap.dedent('''
    import os, signal, time
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rodyn_ros.nodes.sigint import orderly_sigint
    ctrl_c = lambda: os.kill(os.getpid(), signal.SIGINT)
    before = signal.getsignal(signal.SIGINT)

    def probe(h):   # one Ctrl-C; the handler runs in the main thread between bytecodes
        try:
            ctrl_c()
            time.sleep(0.1)
            print('not interrupted')
        except KeyboardInterrupt:
            print('interrupted', h.count)
''')


def run(body: str) -> str:
    proc = subprocess.run([sys.executable, '-c', PRELUDE + textwrap.dedent(body)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'Traceback' not in proc.stderr, proc.stderr
    return proc.stdout.split()


def test_the_first_ctrl_c_is_an_orderly_shutdown_and_the_handler_is_restored():
    """Ctrl-C from another thread while the node takes a flood of messages (where a KeyboardInterrupt once
    surfaced as a pybind11 RuntimeError): spin ends by rclpy's shutdown, returning or raising
    ExternalShutdownException, or an error raised because the context closed under it, never KeyboardInterrupt."""
    out = run('''
        import threading
        from std_msgs.msg import String
        with orderly_sigint() as h:
            rclpy.init()
            node = rclpy.create_node('sigint_probe')
            pub = node.create_publisher(String, 'flood', 10)
            got = []
            node.create_subscription(String, 'flood', got.append, 10)
            node.create_timer(0.001, lambda: pub.publish(String(data='x' * 1000)))
            threading.Timer(0.5, ctrl_c).start()
            try:
                rclpy.spin(node)
                how = 'returned'
            except ExternalShutdownException:
                how = 'raised'
            except Exception:
                how = 'raised' if not rclpy.ok() else 'failed'
            print(how in ('returned', 'raised'), h.count, rclpy.ok(), len(got) > 0)
            node.destroy_node()
            rclpy.try_shutdown()
        print(signal.getsignal(signal.SIGINT) is before)
    ''')
    assert out == ['True', '1', 'False', 'True', 'True']


def test_a_second_ctrl_c_interrupts():
    out = run('''
        with orderly_sigint() as h:
            rclpy.init()
            ctrl_c()
            time.sleep(0.1)
            probe(h)
            rclpy.try_shutdown()
    ''')
    assert out == ['interrupted', '2']


def test_ctrl_c_before_rclpy_init_interrupts():
    out = run('''
        with orderly_sigint() as h:
            probe(h)
    ''')
    assert out == ['interrupted', '1']
