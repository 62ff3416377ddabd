from glob import glob

from setuptools import find_packages, setup

package_name = 'evie_estimator'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='EVIE developers',
    maintainer_email='evie-dev@example.com',
    description='N4SID identification of the lifted ground-effect model',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'observer_node = evie_estimator.observer_node:main',
            'identify = evie_estimator.identification.cli:main',
        ],
    },
)
