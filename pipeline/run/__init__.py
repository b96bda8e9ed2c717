"""Running shots: one shot (runner), many (batch), and the thread pools they use."""
