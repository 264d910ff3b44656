"""Control laws: PID, the cascades with gain scheduling, feed-forward, the C^N split, the observer.

Everything here is pure: plain floats in, plain floats out, time passed in as the period.
"""
