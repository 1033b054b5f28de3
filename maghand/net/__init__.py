"""The networks: preprocessing, Keras layers and models, training (paper protocol and generalist), export, the
exported run (maghand.net.run) and its runtimes, evaluation."""
